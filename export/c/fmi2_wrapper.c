/*
 * Generic FMI 2.0 wrapper around CasADi-generated model functions, for both
 * interfaces of one FMU: Co-Simulation (explicit fixed-step RK4 inside) and
 * Model Exchange (the importer's solver integrates). It knows nothing about
 * the robot.
 *
 * Inputs (compile time, from generated headers):
 *   fmu_model.h   variable tables: FMU_NVAR real variables laid out by value
 *                 reference as [x | der(x) | u | p | h | y], with names,
 *                 kinds, start values and declared ranges (min/max),
 *                 FMU_GUID and the block offsets; it includes <id>_casadi.h,
 *                 the model's CasADi C functions, and names them for this file
 *                   fmu_step(x, u, p, h) -> x_next   one RK4 step of size h
 *                   fmu_eval(x, u, p)    -> (y, xdot) outputs and derivatives
 *                   fmu_fwd(x, u, p, dx, du, dp) -> (dy, dxdot) their forward derivative
 *                   (fmi2GetDirectionalDerivative, both interfaces)
 *                 (their own names are the model's: <id>_step, <id>_eval, so that
 *                 FMUs of two models link into one program)
 * Behaviour, Co-Simulation (fmi2Instantiate with fmi2CoSimulation):
 *   fmi2DoStep(t, H), t the FMU's current time (fmi2Error otherwise), takes floor(H/h) internal RK4 steps of size h (h is the
 *   tunable parameter at FMU_VR_H) plus one shorter step for the remainder, so
 *   any communication step is integrated exactly to t + H. Inputs are held
 *   constant over the communication step (zero-order hold, no input
 *   derivatives).
 * Behaviour, Model Exchange (fmi2ModelExchange): the FMI 2.0 ME state machine
 *   (Initialization -> Event Mode -> Continuous-Time Mode); fmi2SetTime,
 *   fmi2SetContinuousStates and fmi2GetDerivatives evaluate the same fmu_eval
 *   as the co-simulation; the plant has no events (no event indicators, no
 *   discrete states; fmi2NewDiscreteStates asks for nothing) and needs no
 *   fmi2CompletedIntegratorStep (completedIntegratorStepNotNeeded). Tunable
 *   parameters are set in Event Mode, as FMI 2.0 ME requires; rk4.h has no
 *   effect there.
 * Both: outputs and derivatives are evaluated lazily: after a step, a new state
 *   or a fmi2SetReal they are recomputed on the next fmi2GetReal.
 *   fmi2SetReal is accepted for states (initial="exact") until
 *   fmi2ExitInitializationMode, for inputs and parameters until fmi2Terminate
 *   (Model Exchange: parameters not in Continuous-Time Mode),
 *   finite and within their declared range (fmi2Error otherwise); outputs and
 *   derivatives are calculated and cannot be set. fmi2Terminate only after
 *   initialisation (the FMI 2.0 state machine). FMU states (get/set/serialize) are the value
 *   array plus time.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "fmu_model.h"   /* the model's tables, and its CasADi functions (<id>_casadi.h) as fmu_step, fmu_eval */

/* MODE_STEP: Co-Simulation after initialisation; MODE_EVENT and MODE_CONTINUOUS: Model Exchange's Event and
   Continuous-Time Modes */
typedef enum { MODE_INSTANTIATED, MODE_INITIALIZATION, MODE_STEP, MODE_EVENT, MODE_CONTINUOUS, MODE_TERMINATED,
               MODE_ERROR } Mode;

typedef struct {
    char *name;
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment env;
    int logging;
    fmi2Type type;        /* fmi2ModelExchange or fmi2CoSimulation, as instantiated */
    Mode mode;
    double v[FMU_NVAR];   /* all real variables, indexed by value reference */
    double t;             /* current time */
    double t_start;
    int evaluated;        /* outputs and derivatives in v[] match x, u, p */
    int bad_vr;           /* after eval_outputs returned 2: the value reference that is not finite */
    int parameter_set;    /* a parameter set since the last finite evaluation (eval_failed: a singular model) */
    /* CasADi work memory, sized for the larger of the two functions */
    const casadi_real **arg;
    casadi_real **res;
    casadi_int *iw;
    casadi_real *w;
    double x_next[FMU_NX];
    double x_start[FMU_NX];   /* the states where fmi2DoStep began */
} Instance;

typedef struct {
    unsigned magic;
    fmi2Type type;        /* a state of a Co-Simulation instance is no state of a Model Exchange one */
    double t;
    Mode mode;
    double v[FMU_NVAR];
} SavedState;

#define STATE_MAGIC 0x52b4c5u
#define MAX_INTERNAL_STEPS 1e9    /* internal RK4 steps of one fmi2DoStep: its count is a long */

static void log_msg(Instance *c, fmi2Status status, const char *category, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    if (!c || !c->logger) return;
    if (status == fmi2OK && !c->logging) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    c->logger(c->env, c->name, status, category, "%s", buf);
}

static fmi2Status fail(Instance *c, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    log_msg(c, fmi2Error, "logStatusError", "%s", buf);
    return fmi2Error;
}

static int check_instance(fmi2Component c, const char *fn) {
    (void)fn;
    return c != NULL;
}

/* ---- model evaluation ---------------------------------------------------- */
/* the first output or derivative that is not finite (its value reference), or -1: a parameter within its declared
   range can still make the model singular (a motor inertia of 0, a chain without mass at its tip), and the NaN it
   gives had returned fmi2OK, to surface later as a diverged integrator */
static int not_finite(const Instance *c) {
    int i;
    for (i = 0; i < FMU_NX; i++)
        if (!isfinite(c->v[FMU_VR_DX + i])) return FMU_VR_DX + i;
    for (i = 0; i < FMU_NY; i++)
        if (!isfinite(c->v[FMU_VR_Y + i])) return FMU_VR_Y + i;
    return -1;
}

/* 0: outputs and derivatives evaluated and finite; 1: the evaluation failed; 2: one is not finite (c->bad_vr) */
static int eval_outputs(Instance *c) {
    if (c->evaluated) return 0;
    c->arg[0] = c->v + FMU_VR_X;
    c->arg[1] = c->v + FMU_VR_U;
    c->arg[2] = c->v + FMU_VR_P;
    c->res[0] = c->v + FMU_VR_Y;
    c->res[1] = c->v + FMU_VR_DX;
    if (fmu_eval(c->arg, c->res, c->iw, c->w, 0)) return 1;
    c->bad_vr = not_finite(c);
    if (c->bad_vr >= 0) return 2;
    c->evaluated = 1;
    c->parameter_set = 0;
    return 0;
}

static int initialised(const Instance *c);

/* the message of an eval_outputs failure `why` (1 or 2) at time t, in `fn`. A value that is not finite at the
   start (fmi2ExitInitializationMode), or after a parameter was set (in Event Mode), is a singular model,
   fmi2Error; else, in Model Exchange, states an integrator's trial step put outside the model's domain:
   fmi2Discard, so that it may retry with a smaller step (FMI 2.0 section 2.1.3) */
static fmi2Status eval_failed(Instance *c, int why, const char *fn) {
    char buf[512];
    if (why == 1) return fail(c, "%s: model evaluation failed at t=%g", fn, c->t);
    if (c->type == fmi2ModelExchange && initialised(c) && !c->parameter_set) {
        snprintf(buf, sizeof buf, "%s: '%s' is %g at t=%g, at these states: outside the model's domain (a smaller step "
                 "may recover)", fn, fmu_var_name[c->bad_vr], c->v[c->bad_vr], c->t);
        log_msg(c, fmi2Discard, "logStatusDiscard", "%s", buf);
        return fmi2Discard;
    }
    return fail(c, "%s: '%s' is %g at t=%g: the model is singular there (a parameter at the end of its declared range, "
                "e.g. an inertia or mass of 0, or states far outside their range)", fn, fmu_var_name[c->bad_vr],
                c->v[c->bad_vr], c->t);
}

static int rk4_step(Instance *c, double h) {
    c->arg[0] = c->v + FMU_VR_X;
    c->arg[1] = c->v + FMU_VR_U;
    c->arg[2] = c->v + FMU_VR_P;
    c->arg[3] = &h;
    c->res[0] = c->x_next;
    if (fmu_step(c->arg, c->res, c->iw, c->w, 0)) return 1;
    memcpy(c->v + FMU_VR_X, c->x_next, sizeof c->x_next);
    return 0;
}

/* after fmi2ExitInitializationMode and before fmi2Terminate or an error, in either interface */
static int initialised(const Instance *c) {
    return c->mode == MODE_STEP || c->mode == MODE_EVENT || c->mode == MODE_CONTINUOUS;
}

static void reset_values(Instance *c) {
    memcpy(c->v, fmu_var_start, sizeof c->v);
    c->t = 0.0;
    c->t_start = 0.0;
    c->evaluated = 0;
    c->parameter_set = 0;
    c->mode = MODE_INSTANTIATED;
}

/* ---- common functions ---------------------------------------------------- */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories, const fmi2String categories[]) {
    (void)nCategories;
    (void)categories;
    if (!check_instance(c, "fmi2SetDebugLogging")) return fmi2Error;
    ((Instance *)c)->logging = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance *c;
    casadi_int sz_arg, sz_res, sz_iw, sz_w, a2, r2, i2, w2;
    (void)fmuResourceLocation;
    (void)visible;
    int known_type = fmuType == fmi2CoSimulation || fmuType == fmi2ModelExchange;
    if (!known_type || !fmuGUID || strcmp(fmuGUID, FMU_GUID) != 0) {
        if (functions && functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                              !known_type ? "%s: fmuType is neither fmi2ModelExchange nor fmi2CoSimulation"
                                          : "%s: GUID does not match this binary",
                              FMU_MODEL_NAME);
        return NULL;
    }
    c = (Instance *)calloc(1, sizeof(Instance));
    if (!c) return NULL;
    c->name = (char *)malloc(strlen(instanceName ? instanceName : "") + 1);
    if (c->name) strcpy(c->name, instanceName ? instanceName : "");
    c->logger = functions ? functions->logger : NULL;
    c->env = functions ? functions->componentEnvironment : NULL;
    c->logging = loggingOn ? 1 : 0;
    fmu_step_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    fmu_eval_work(&a2, &r2, &i2, &w2);
    if (a2 > sz_arg) sz_arg = a2;
    if (r2 > sz_res) sz_res = r2;
    if (i2 > sz_iw) sz_iw = i2;
    if (w2 > sz_w) sz_w = w2;
    fmu_fwd_work(&a2, &r2, &i2, &w2);
    if (a2 > sz_arg) sz_arg = a2;
    if (r2 > sz_res) sz_res = r2;
    if (i2 > sz_iw) sz_iw = i2;
    if (w2 > sz_w) sz_w = w2;
    c->arg = (const casadi_real **)calloc((size_t)sz_arg + 1, sizeof(casadi_real *));
    c->res = (casadi_real **)calloc((size_t)sz_res + 1, sizeof(casadi_real *));
    c->iw = (casadi_int *)calloc((size_t)sz_iw + 1, sizeof(casadi_int));
    c->w = (casadi_real *)calloc((size_t)sz_w + 1, sizeof(casadi_real));
    if (!c->name || !c->arg || !c->res || !c->iw || !c->w) {
        fmi2FreeInstance(c);
        return NULL;
    }
    c->type = fmuType;
    reset_values(c);
    log_msg(c, fmi2OK, "logCalls", "fmi2Instantiate: %s, %s, %d variables", FMU_MODEL_NAME,
            fmuType == fmi2ModelExchange ? "Model Exchange" : "Co-Simulation", FMU_NVAR);
    return c;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (!inst) return;
    free(inst->name);
    free((void *)inst->arg);
    free(inst->res);
    free(inst->iw);
    free(inst->w);
    free(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    Instance *inst = (Instance *)c;
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    if (!check_instance(c, "fmi2SetupExperiment")) return fmi2Error;
    if (inst->mode != MODE_INSTANTIATED) return fail(inst, "fmi2SetupExperiment: only allowed after instantiation");
    if (!isfinite(startTime)) return fail(inst, "fmi2SetupExperiment: startTime %g is not a finite number", startTime);
    inst->t_start = startTime;
    inst->t = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (!check_instance(c, "fmi2EnterInitializationMode")) return fmi2Error;
    if (inst->mode != MODE_INSTANTIATED) return fail(inst, "fmi2EnterInitializationMode: only allowed after instantiation");
    inst->mode = MODE_INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *inst = (Instance *)c;
    int why;
    if (!check_instance(c, "fmi2ExitInitializationMode")) return fmi2Error;
    if (inst->mode != MODE_INITIALIZATION) return fail(inst, "fmi2ExitInitializationMode: not in initialization mode");
    if (inst->type == fmi2CoSimulation && !(inst->v[FMU_VR_H] > 0.0))
        return fail(inst, "parameter %s must be > 0, is %g", fmu_var_name[FMU_VR_H], inst->v[FMU_VR_H]);
    why = eval_outputs(inst);
    if (why) return eval_failed(inst, why, "fmi2ExitInitializationMode");
    /* FMI 2.0 ME: Event Mode follows the initialisation; CS: stepping */
    inst->mode = inst->type == fmi2ModelExchange ? MODE_EVENT : MODE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (!check_instance(c, "fmi2Terminate")) return fmi2Error;
    /* FMI 2.0 state machine: after initialisation, not before it or twice; after a failed step too, since
       importers terminate before they free an instance whatever happened */
    if (!initialised(inst) && inst->mode != MODE_ERROR)
        return fail(inst, "fmi2Terminate: only allowed after fmi2ExitInitializationMode, once");
    inst->mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    if (!check_instance(c, "fmi2Reset")) return fmi2Error;
    reset_values((Instance *)c);
    return fmi2OK;
}

/* ---- variable access ----------------------------------------------------- */
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Instance *inst = (Instance *)c;
    size_t i;
    if (!check_instance(c, "fmi2GetReal")) return fmi2Error;
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    for (i = 0; i < nvr; i++)
        if (vr[i] >= FMU_NVAR) return fail(inst, "fmi2GetReal: no variable with value reference %u", (unsigned)vr[i]);
    for (i = 0; i < nvr; i++) {
        if (fmu_var_kind[vr[i]] == FMU_KIND_OUTPUT || fmu_var_kind[vr[i]] == FMU_KIND_DERIVATIVE) {
            int why = eval_outputs(inst);
            if (why) return eval_failed(inst, why, "fmi2GetReal");
            break;
        }
    }
    for (i = 0; i < nvr; i++) value[i] = inst->v[vr[i]];
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Instance *inst = (Instance *)c;
    size_t i;
    if (!check_instance(c, "fmi2SetReal")) return fmi2Error;
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= FMU_NVAR) return fail(inst, "fmi2SetReal: no variable with value reference %u", (unsigned)vr[i]);
        if (fmu_var_kind[vr[i]] == FMU_KIND_OUTPUT || fmu_var_kind[vr[i]] == FMU_KIND_DERIVATIVE)
            return fail(inst, "fmi2SetReal: '%s' is calculated and cannot be set (value %g)", fmu_var_name[vr[i]], value[i]);
        /* NaN passes every comparison below, and +-Inf is inside an unbounded range: a non-finite value
           would only surface later as a diverged step with a misleading message */
        if (!isfinite(value[i]))
            return fail(inst, "fmi2SetReal: '%s' = %g is not a finite number", fmu_var_name[vr[i]], value[i]);
        if (vr[i] == FMU_VR_H && !(value[i] > 0.0))
            return fail(inst, "fmi2SetReal: parameter '%s' must be > 0, got %g", fmu_var_name[vr[i]], value[i]);
        /* outside the declared range (a negative mass or friction): not the plant the FMU describes */
        if (value[i] < fmu_var_min[vr[i]] || value[i] > fmu_var_max[vr[i]])
            return fail(inst, "fmi2SetReal: '%s' = %g is outside its declared range [%g, %g]", fmu_var_name[vr[i]],
                        value[i], fmu_var_min[vr[i]], fmu_var_max[vr[i]]);
        /* the value first (its message names what is wrong with it), then the FMI 2.0 state machine: after
           initialisation only inputs and tunable parameters, after fmi2Terminate or an error nothing (a state
           set mid-run would jump the integration without the master knowing) */
        if (inst->mode == MODE_TERMINATED || inst->mode == MODE_ERROR)
            return fail(inst, "fmi2SetReal: not allowed after %s (only fmi2Reset)",
                        inst->mode == MODE_ERROR ? "an error" : "fmi2Terminate");
        if (fmu_var_kind[vr[i]] == FMU_KIND_STATE && initialised(inst))
            return fail(inst, "fmi2SetReal: '%s' is a state (initial=\"exact\"): settable only before "
                        "fmi2ExitInitializationMode%s", fmu_var_name[vr[i]],
                        inst->type == fmi2ModelExchange ? " (then by fmi2SetContinuousStates)" : "");
        /* FMI 2.0 ME: in Continuous-Time Mode only continuous inputs; a parameter changes in Event Mode */
        if (fmu_var_kind[vr[i]] == FMU_KIND_PARAMETER && inst->mode == MODE_CONTINUOUS)
            return fail(inst, "fmi2SetReal: parameter '%s' is settable in Event Mode, not in Continuous-Time Mode "
                        "(fmi2EnterEventMode first)", fmu_var_name[vr[i]]);
    }
    for (i = 0; i < nvr; i++) {
        inst->v[vr[i]] = value[i];
        if (fmu_var_kind[vr[i]] == FMU_KIND_PARAMETER) inst->parameter_set = 1;
    }
    if (nvr > 0) inst->evaluated = 0;
    return fmi2OK;
}

/* The FMU has no Integer, Boolean or String variables. */
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}

/* ---- FMU state ----------------------------------------------------------- */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    Instance *inst = (Instance *)c;
    SavedState *s;
    if (!check_instance(c, "fmi2GetFMUstate") || !FMUstate) return fmi2Error;
    s = (SavedState *)(*FMUstate ? *FMUstate : malloc(sizeof(SavedState)));
    if (!s) return fmi2Error;
    memset(s, 0, sizeof *s);   /* the padding too: the same state serializes to the same bytes */
    s->magic = STATE_MAGIC;
    s->type = inst->type;
    s->t = inst->t;
    s->mode = inst->mode;
    memcpy(s->v, inst->v, sizeof s->v);
    *FMUstate = s;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    Instance *inst = (Instance *)c;
    const SavedState *s = (const SavedState *)FMUstate;
    if (!check_instance(c, "fmi2SetFMUstate") || !s || s->magic != STATE_MAGIC) return fmi2Error;
    if (s->type != inst->type)
        return fail(inst, "fmi2SetFMUstate: a state of a %s instance, this is a %s one",
                    s->type == fmi2ModelExchange ? "Model Exchange" : "Co-Simulation",
                    inst->type == fmi2ModelExchange ? "Model Exchange" : "Co-Simulation");
    inst->t = s->t;
    inst->mode = s->mode;
    memcpy(inst->v, s->v, sizeof inst->v);
    inst->evaluated = 0;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    if (!check_instance(c, "fmi2FreeFMUstate") || !FMUstate) return fmi2Error;
    free(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)FMUstate;
    if (!check_instance(c, "fmi2SerializedFMUstateSize") || !size) return fmi2Error;
    *size = sizeof(SavedState);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    if (!check_instance(c, "fmi2SerializeFMUstate") || !FMUstate || size < sizeof(SavedState)) return fmi2Error;
    memcpy(serializedState, FMUstate, sizeof(SavedState));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size, fmi2FMUstate *FMUstate) {
    SavedState *s;
    if (!check_instance(c, "fmi2DeSerializeFMUstate") || !FMUstate) return fmi2Error;
    if (size != sizeof(SavedState))
        return fail((Instance *)c, "fmi2DeSerializeFMUstate: %u bytes, a state of this FMU has %u (another build's?)",
                    (unsigned)size, (unsigned)sizeof(SavedState));
    s = (SavedState *)malloc(sizeof(SavedState));
    if (!s) return fmi2Error;
    memcpy(s, serializedState, sizeof(SavedState));
    if (s->magic != STATE_MAGIC) {
        free(s);
        return fail((Instance *)c, "fmi2DeSerializeFMUstate: not a state of this FMU");
    }
    *FMUstate = s;
    return fmi2OK;
}

/* d(unknowns)/d(knowns) . dvKnown (FMI 2.0 section 2.1.9): unknowns are derivatives and outputs, knowns states
   and inputs, and parameters too before initialisation ends (the initial unknowns' dependencies); from fmu_fwd,
   CasADi's forward derivative of the same equations as fmu_eval */
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    Instance *inst = (Instance *)c;
    double seed[FMU_NX + FMU_NU + FMU_NP] = {0.0}, dy[FMU_NY + 1], dxdot[FMU_NX];
    size_t i;
    int in_init;
    if (!check_instance(c, "fmi2GetDirectionalDerivative")) return fmi2Error;
    in_init = inst->mode == MODE_INITIALIZATION;
    if (!(in_init || initialised(inst)))
        return fail(inst, "fmi2GetDirectionalDerivative: only allowed from fmi2EnterInitializationMode until "
                    "fmi2Terminate");
    if ((nUnknown > 0 && (!vUnknown_ref || !dvUnknown)) || (nKnown > 0 && (!vKnown_ref || !dvKnown)))
        return fail(inst, "fmi2GetDirectionalDerivative: a NULL array");
    for (i = 0; i < nKnown; i++) {
        fmi2ValueReference vr = vKnown_ref[i];
        int kind = vr < FMU_NVAR ? fmu_var_kind[vr] : -1;
        if (kind == FMU_KIND_STATE) seed[vr - FMU_VR_X] += dvKnown[i];
        else if (kind == FMU_KIND_INPUT) seed[FMU_NX + vr - FMU_VR_U] += dvKnown[i];
        else if (kind == FMU_KIND_PARAMETER && in_init && vr != FMU_VR_H)
            seed[FMU_NX + FMU_NU + vr - FMU_VR_P] += dvKnown[i];
        else
            return fail(inst, "fmi2GetDirectionalDerivative: known %u (%s) is not a state or an input%s",
                        (unsigned)vr, vr < FMU_NVAR ? fmu_var_name[vr] : "no variable",
                        in_init ? " or a parameter of the equations" : " (parameters: in initialization mode)");
        if (!isfinite(dvKnown[i]))
            return fail(inst, "fmi2GetDirectionalDerivative: the seed of '%s' is not finite", fmu_var_name[vr]);
    }
    for (i = 0; i < nUnknown; i++) {
        fmi2ValueReference vr = vUnknown_ref[i];
        if (vr >= FMU_NVAR || (fmu_var_kind[vr] != FMU_KIND_DERIVATIVE && fmu_var_kind[vr] != FMU_KIND_OUTPUT))
            return fail(inst, "fmi2GetDirectionalDerivative: unknown %u (%s) is not a derivative or an output",
                        (unsigned)vr, vr < FMU_NVAR ? fmu_var_name[vr] : "no variable");
    }
    inst->arg[0] = inst->v + FMU_VR_X;
    inst->arg[1] = inst->v + FMU_VR_U;
    inst->arg[2] = inst->v + FMU_VR_P;
    inst->arg[3] = seed;
    inst->arg[4] = seed + FMU_NX;
    inst->arg[5] = seed + FMU_NX + FMU_NU;
    inst->res[0] = dy;
    inst->res[1] = dxdot;
    if (fmu_fwd(inst->arg, inst->res, inst->iw, inst->w, 0))
        return fail(inst, "fmi2GetDirectionalDerivative: model evaluation failed at t=%g", inst->t);
    for (i = 0; i < nUnknown; i++) {
        fmi2ValueReference vr = vUnknown_ref[i];
        dvUnknown[i] = fmu_var_kind[vr] == FMU_KIND_DERIVATIVE ? dxdot[vr - FMU_VR_DX] : dy[vr - FMU_VR_Y];
        if (!isfinite(dvUnknown[i])) {     /* as eval_failed decides: Discard at states outside the domain */
            inst->bad_vr = (int)vr;
            inst->v[vr] = dvUnknown[i];     /* the message's value (the variable is re-evaluated before any read) */
            inst->evaluated = 0;
            return eval_failed(inst, 2, "fmi2GetDirectionalDerivative");
        }
    }
    return fmi2OK;
}

/* ---- co-simulation ------------------------------------------------------- */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return fail((Instance *)c, "fmi2SetRealInputDerivatives: inputs are held constant (canInterpolateInputs=false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return fail((Instance *)c, "fmi2GetRealOutputDerivatives is not provided (maxOutputDerivativeOrder=0)");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Instance *inst = (Instance *)c;
    double h, H = communicationStepSize, rest, failed_at = 0.0;
    long n, k;
    int i, bad = -1, failed = 0;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!check_instance(c, "fmi2DoStep")) return fmi2Error;
    if (inst->type != fmi2CoSimulation) return fail(inst, "fmi2DoStep: a Model Exchange instance is not stepped");
    if (inst->mode != MODE_STEP) return fail(inst, "fmi2DoStep: only allowed after fmi2ExitInitializationMode and before fmi2Terminate");
    if (!(H >= 0.0) || !isfinite(H)) return fail(inst, "fmi2DoStep: communication step must be a finite number >= 0, got %g", H);
    /* NaN passed the time check below (a comparison with NaN is false), and the FMU's time became NaN */
    if (!isfinite(currentCommunicationPoint))
        return fail(inst, "fmi2DoStep: currentCommunicationPoint %g is not a finite number", currentCommunicationPoint);
    /* a step from another time than where the last one ended (or the restored FMU state's) is a master's error:
       integrated as asked, it would shift the whole run in time (as the Reference-FMUs refuse it) */
    if (fabs(currentCommunicationPoint - inst->t) > 1e-9 * (1.0 + fabs(inst->t)))
        return fail(inst, "fmi2DoStep: currentCommunicationPoint = %.17g is not the FMU's time %.17g (step from where "
                    "the last step ended, or restore an FMU state first)", currentCommunicationPoint, inst->t);
    h = inst->v[FMU_VR_H];
    /* integer number of internal steps plus one remainder step; a remainder
       below 1e-9 internal steps is rounding of H, not a step. The count is bounded before it is cast (a cast
       beyond LONG_MAX is undefined: a step of 1e300 s had run one internal step) */
    if (H / h > MAX_INTERNAL_STEPS)
        return fail(inst, "fmi2DoStep: a communication step of %g s is %g internal steps of %s = %g s, more than %g",
                    H, H / h, fmu_var_name[FMU_VR_H], h, (double)MAX_INTERNAL_STEPS);
    n = (long)floor(H / h + 1e-9);
    rest = H - (double)n * h;
    if (rest < 1e-9 * h) rest = 0.0;
    /* the states at the step's start, put back if it fails: they are the ones of fmi2LastSuccessfulTime */
    memcpy(inst->x_start, inst->v + FMU_VR_X, sizeof inst->x_start);
    for (k = 0; k <= n && !failed; k++) {
        double hk = k < n ? h : rest;
        if (hk > 0.0 && rk4_step(inst, hk)) failed = 1;
        for (i = 0; i < FMU_NX && !failed; i++)
            if (!isfinite(inst->v[FMU_VR_X + i])) {
                failed = 1;
                bad = i;
            }
        if (failed) failed_at = currentCommunicationPoint + (double)k * h;
    }
    inst->evaluated = 0;
    if (failed) {
        memcpy(inst->v + FMU_VR_X, inst->x_start, sizeof inst->x_start);
        inst->mode = MODE_ERROR;
        /* the FMU's time stays where the last successful step ended (fmi2LastSuccessfulTime), its states too */
        if (bad < 0) return fail(inst, "model evaluation failed at t=%g", failed_at);
        /* a parameter within its declared range may make the model singular (wrist.J = 0 with finite derivatives
           at the start state): named as a cause too, since a smaller step cannot mend that */
        return fail(inst, "state '%s' is not finite after an internal step from t=%g (integrator diverged: reduce the "
                    "internal step or the inputs; or a parameter makes the model singular, e.g. an inertia of 0); "
                    "the states are left at t=%g", fmu_var_name[FMU_VR_X + bad], failed_at, inst->t);
    }
    inst->t = currentCommunicationPoint + H;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    return fail((Instance *)c, "fmi2CancelStep: fmi2DoStep never returns fmi2Pending");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s;
    if (!check_instance(c, "fmi2GetStatus") || !value) return fmi2Error;
    *value = fmi2OK;  /* DoStep is synchronous, never pending */
    return fmi2OK;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    if (!check_instance(c, "fmi2GetRealStatus") || !value) return fmi2Error;
    if (s != fmi2LastSuccessfulTime) return fmi2Discard;
    *value = ((Instance *)c)->t;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s; (void)value;
    return c ? fmi2Discard : fmi2Error;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    if (!check_instance(c, "fmi2GetBooleanStatus") || !value) return fmi2Error;
    if (s != fmi2Terminated) return fmi2Discard;
    *value = fmi2False;  /* the FMU never requests termination */
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    if (!check_instance(c, "fmi2GetStringStatus") || !value) return fmi2Error;
    if (s != fmi2PendingStatus) return fmi2Discard;
    *value = "";
    return fmi2OK;
}

/* ---- model exchange ------------------------------------------------------ */
static int is_me(Instance *c, const char *fn, int modes_ok) {
    if (c->type != fmi2ModelExchange) {
        fail(c, "%s: a Co-Simulation instance has no Model Exchange functions", fn);
        return 0;
    }
    if (!modes_ok) {
        fail(c, "%s: not allowed in this state of the FMI 2.0 Model Exchange state machine", fn);
        return 0;
    }
    return 1;
}

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (!check_instance(c, "fmi2EnterEventMode")) return fmi2Error;
    if (!is_me(inst, "fmi2EnterEventMode", inst->mode == MODE_EVENT || inst->mode == MODE_CONTINUOUS)) return fmi2Error;
    inst->mode = MODE_EVENT;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    Instance *inst = (Instance *)c;
    if (!check_instance(c, "fmi2NewDiscreteStates") || !eventInfo) return fmi2Error;
    if (!is_me(inst, "fmi2NewDiscreteStates", inst->mode == MODE_EVENT)) return fmi2Error;
    /* no discrete states, no time events: nothing to iterate */
    eventInfo->newDiscreteStatesNeeded = fmi2False;
    eventInfo->terminateSimulation = fmi2False;
    eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    eventInfo->valuesOfContinuousStatesChanged = fmi2False;
    eventInfo->nextEventTimeDefined = fmi2False;
    eventInfo->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (!check_instance(c, "fmi2EnterContinuousTimeMode")) return fmi2Error;
    if (!is_me(inst, "fmi2EnterContinuousTimeMode", inst->mode == MODE_EVENT)) return fmi2Error;
    inst->mode = MODE_CONTINUOUS;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    Instance *inst = (Instance *)c;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!check_instance(c, "fmi2CompletedIntegratorStep") || !enterEventMode || !terminateSimulation) return fmi2Error;
    if (!is_me(inst, "fmi2CompletedIntegratorStep", inst->mode == MODE_CONTINUOUS)) return fmi2Error;
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    Instance *inst = (Instance *)c;
    if (!check_instance(c, "fmi2SetTime")) return fmi2Error;
    if (!is_me(inst, "fmi2SetTime", inst->mode == MODE_EVENT || inst->mode == MODE_CONTINUOUS)) return fmi2Error;
    if (!isfinite(time)) return fail(inst, "fmi2SetTime: time %g is not a finite number", time);
    inst->t = time;   /* the plant is time-invariant: the derivatives do not change */
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    Instance *inst = (Instance *)c;
    size_t i;
    if (!check_instance(c, "fmi2SetContinuousStates")) return fmi2Error;
    if (!is_me(inst, "fmi2SetContinuousStates", inst->mode == MODE_CONTINUOUS)) return fmi2Error;
    if (nx != FMU_NX || !x) return fail(inst, "fmi2SetContinuousStates: %u states given, the FMU has %d", (unsigned)nx, FMU_NX);
    for (i = 0; i < nx; i++)
        if (!isfinite(x[i]))
            return fail(inst, "fmi2SetContinuousStates: state '%s' = %g is not a finite number (the importer's "
                        "integrator diverged?)", fmu_var_name[FMU_VR_X + i], x[i]);
    memcpy(inst->v + FMU_VR_X, x, sizeof(double) * FMU_NX);
    inst->evaluated = 0;
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    Instance *inst = (Instance *)c;
    int why;
    if (!check_instance(c, "fmi2GetDerivatives")) return fmi2Error;
    if (!is_me(inst, "fmi2GetDerivatives", initialised(inst) || inst->mode == MODE_TERMINATED)) return fmi2Error;
    if (nx != FMU_NX || !derivatives) return fail(inst, "fmi2GetDerivatives: %u derivatives asked for, the FMU has %d", (unsigned)nx, FMU_NX);
    why = eval_outputs(inst);
    if (why) return eval_failed(inst, why, "fmi2GetDerivatives");
    memcpy(derivatives, inst->v + FMU_VR_DX, sizeof(double) * FMU_NX);
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    Instance *inst = (Instance *)c;
    (void)eventIndicators;
    if (!check_instance(c, "fmi2GetEventIndicators")) return fmi2Error;
    if (!is_me(inst, "fmi2GetEventIndicators", 1)) return fmi2Error;
    return ni == 0 ? fmi2OK : fail(inst, "fmi2GetEventIndicators: %u asked for, the FMU has none", (unsigned)ni);
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    Instance *inst = (Instance *)c;
    if (!check_instance(c, "fmi2GetContinuousStates")) return fmi2Error;
    /* FMI 2.0 section 3.2.3: from Initialization Mode on (an importer reads the initial states there) */
    if (!is_me(inst, "fmi2GetContinuousStates", initialised(inst) || inst->mode == MODE_INITIALIZATION ||
               inst->mode == MODE_TERMINATED || inst->mode == MODE_ERROR)) return fmi2Error;
    if (nx != FMU_NX || !x) return fail(inst, "fmi2GetContinuousStates: %u states asked for, the FMU has %d", (unsigned)nx, FMU_NX);
    memcpy(x, inst->v + FMU_VR_X, sizeof(double) * FMU_NX);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    Instance *inst = (Instance *)c;
    size_t i;
    if (!check_instance(c, "fmi2GetNominalsOfContinuousStates")) return fmi2Error;
    if (!is_me(inst, "fmi2GetNominalsOfContinuousStates", 1)) return fmi2Error;
    if (nx != FMU_NX || !x_nominal) return fail(inst, "fmi2GetNominalsOfContinuousStates: %u asked for, the FMU has %d", (unsigned)nx, FMU_NX);
    for (i = 0; i < nx; i++) x_nominal[i] = 1.0;   /* no nominal declared: 1, as FMI 2.0 defaults */
    return fmi2OK;
}
