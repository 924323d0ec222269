/*
 * Minimal independent FMI importer in C, used to time raw FMI calls and to
 * cross-check the FMUs outside fmpy (benchmarks/bench_fmu.py, tests).
 *
 * Usage:
 *   fmi_call_timer me LIB TOKEN N [set:VR=VALUE ...] [get:VR ...]
 *       FMI 3.0 Model Exchange: instantiate, set, initialise, continuous-time
 *       mode, then N times fmi3SetContinuousStates + fmi3GetContinuousStateDerivatives
 *       at the initial state.
 *   fmi_call_timer cs LIB GUID N H [set:VR=VALUE ...] [get:VR ...]
 *       FMI 2.0 Co-Simulation: instantiate, set (in initialisation mode),
 *       then N calls fmi2DoStep of size H from t = 0.
 * Output (stdout): "seconds_per_call <s>", then "value <VR> <v>" for each get:
 * (after the loop; for ME the derivatives are also printed as "der <i> <v>").
 * Exit status 1 with a message on stderr if any FMI call fails.
 */
#define _POSIX_C_SOURCE 199309L
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "fmi2Functions.h"
#include "fmi3Functions.h"

#define MAX_VARS 256

static unsigned set_vr[MAX_VARS], get_vr[MAX_VARS];
static double set_val[MAX_VARS], get_val[MAX_VARS];
static size_t n_set, n_get;

static void die(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fputc('\n', stderr);
    exit(1);
}

static void *sym(void *lib, const char *name) {
    void *f = dlsym(lib, name);
    if (!f) die("symbol %s not found: %s", name, dlerror());
    return f;
}

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static void parse_vars(int argc, char **argv, int first) {
    int i;
    for (i = first; i < argc; i++) {
        if (strncmp(argv[i], "set:", 4) == 0 && n_set < MAX_VARS) {
            if (sscanf(argv[i] + 4, "%u=%lf", &set_vr[n_set], &set_val[n_set]) != 2) die("bad argument %s", argv[i]);
            n_set++;
        } else if (strncmp(argv[i], "get:", 4) == 0 && n_get < MAX_VARS) {
            if (sscanf(argv[i] + 4, "%u", &get_vr[n_get]) != 1) die("bad argument %s", argv[i]);
            n_get++;
        } else {
            die("bad argument %s", argv[i]);
        }
    }
}

static void logger2(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                    fmi2String message, ...) {
    va_list ap;
    (void)env;
    (void)status;
    fprintf(stderr, "[%s] %s: ", name, category);
    va_start(ap, message);
    vfprintf(stderr, message, ap);
    va_end(ap);
    fputc('\n', stderr);
}

static int run_cs(void *lib, const char *guid, long n, double h) {
    fmi2CallbackFunctions cb = {logger2, calloc, free, NULL, NULL};
    fmi2InstantiateTYPE *inst = (fmi2InstantiateTYPE *)sym(lib, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup = (fmi2SetupExperimentTYPE *)sym(lib, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = (fmi2EnterInitializationModeTYPE *)sym(lib, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exit_ = (fmi2ExitInitializationModeTYPE *)sym(lib, "fmi2ExitInitializationMode");
    fmi2SetRealTYPE *set = (fmi2SetRealTYPE *)sym(lib, "fmi2SetReal");
    fmi2GetRealTYPE *get = (fmi2GetRealTYPE *)sym(lib, "fmi2GetReal");
    fmi2DoStepTYPE *step = (fmi2DoStepTYPE *)sym(lib, "fmi2DoStep");
    fmi2TerminateTYPE *term = (fmi2TerminateTYPE *)sym(lib, "fmi2Terminate");
    fmi2FreeInstanceTYPE *freei = (fmi2FreeInstanceTYPE *)sym(lib, "fmi2FreeInstance");
    fmi2Component c = inst("timer", fmi2CoSimulation, guid, "", &cb, fmi2False, fmi2False);
    double t0, t1, t = 0.0;
    long k;
    size_t i;
    if (!c) die("fmi2Instantiate failed");
    if (setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) != fmi2OK) die("fmi2SetupExperiment failed");
    if (enter(c) != fmi2OK) die("fmi2EnterInitializationMode failed");
    if (n_set && set(c, set_vr, n_set, set_val) != fmi2OK) die("fmi2SetReal failed");
    if (exit_(c) != fmi2OK) die("fmi2ExitInitializationMode failed");
    t0 = now();
    for (k = 0; k < n; k++) {
        if (step(c, t, h, fmi2True) != fmi2OK) die("fmi2DoStep failed at t=%g", t);
        t = (k + 1) * h;
    }
    t1 = now();
    if (n_get && get(c, get_vr, n_get, get_val) != fmi2OK) die("fmi2GetReal failed");
    printf("seconds_per_call %.9e\n", (t1 - t0) / (n > 0 ? n : 1));
    for (i = 0; i < n_get; i++) printf("value %u %.17g\n", get_vr[i], get_val[i]);
    term(c);
    freei(c);
    return 0;
}

static int run_me(void *lib, const char *token, long n) {
    fmi3InstantiateModelExchangeTYPE *inst = (fmi3InstantiateModelExchangeTYPE *)sym(lib, "fmi3InstantiateModelExchange");
    fmi3EnterInitializationModeTYPE *enter = (fmi3EnterInitializationModeTYPE *)sym(lib, "fmi3EnterInitializationMode");
    fmi3ExitInitializationModeTYPE *exit_ = (fmi3ExitInitializationModeTYPE *)sym(lib, "fmi3ExitInitializationMode");
    fmi3EnterContinuousTimeModeTYPE *ctm = (fmi3EnterContinuousTimeModeTYPE *)sym(lib, "fmi3EnterContinuousTimeMode");
    fmi3SetFloat64TYPE *set = (fmi3SetFloat64TYPE *)sym(lib, "fmi3SetFloat64");
    fmi3GetFloat64TYPE *get = (fmi3GetFloat64TYPE *)sym(lib, "fmi3GetFloat64");
    fmi3GetNumberOfContinuousStatesTYPE *nstates = (fmi3GetNumberOfContinuousStatesTYPE *)sym(lib, "fmi3GetNumberOfContinuousStates");
    fmi3GetContinuousStatesTYPE *getx = (fmi3GetContinuousStatesTYPE *)sym(lib, "fmi3GetContinuousStates");
    fmi3SetContinuousStatesTYPE *setx = (fmi3SetContinuousStatesTYPE *)sym(lib, "fmi3SetContinuousStates");
    fmi3GetContinuousStateDerivativesTYPE *getdx = (fmi3GetContinuousStateDerivativesTYPE *)sym(lib, "fmi3GetContinuousStateDerivatives");
    fmi3TerminateTYPE *term = (fmi3TerminateTYPE *)sym(lib, "fmi3Terminate");
    fmi3FreeInstanceTYPE *freei = (fmi3FreeInstanceTYPE *)sym(lib, "fmi3FreeInstance");
    fmi3Instance c = inst("timer", token, "", fmi3False, fmi3False, NULL, NULL);
    size_t nx, i;
    double *x, *dx, t0, t1;
    long k;
    if (!c) die("fmi3InstantiateModelExchange failed");
    if (n_set && set(c, set_vr, n_set, set_val, n_set) != fmi3OK) die("fmi3SetFloat64 failed");
    if (enter(c, fmi3False, 0.0, 0.0, fmi3False, 0.0) != fmi3OK) die("fmi3EnterInitializationMode failed");
    if (exit_(c) != fmi3OK) die("fmi3ExitInitializationMode failed");
    if (ctm(c) != fmi3OK) die("fmi3EnterContinuousTimeMode failed");
    if (nstates(c, &nx) != fmi3OK) die("fmi3GetNumberOfContinuousStates failed");
    x = (double *)calloc(nx, sizeof(double));
    dx = (double *)calloc(nx, sizeof(double));
    if (getx(c, x, nx) != fmi3OK) die("fmi3GetContinuousStates failed");
    t0 = now();
    for (k = 0; k < n; k++) {
        if (setx(c, x, nx) != fmi3OK || getdx(c, dx, nx) != fmi3OK) die("derivative evaluation failed");
    }
    t1 = now();
    if (n_get && get(c, get_vr, n_get, get_val, n_get) != fmi3OK) die("fmi3GetFloat64 failed");
    printf("seconds_per_call %.9e\n", (t1 - t0) / (n > 0 ? n : 1));
    for (i = 0; i < nx; i++) printf("der %zu %.17g\n", i, dx[i]);
    for (i = 0; i < n_get; i++) printf("value %u %.17g\n", get_vr[i], get_val[i]);
    term(c);
    freei(c);
    free(x);
    free(dx);
    return 0;
}

int main(int argc, char **argv) {
    void *lib;
    if (argc < 5) die("usage: %s me LIB TOKEN N [set:VR=V ...] [get:VR ...] | cs LIB GUID N H [...]", argv[0]);
    lib = dlopen(argv[2], RTLD_NOW | RTLD_LOCAL);
    if (!lib) die("cannot load %s: %s", argv[2], dlerror());
    if (strcmp(argv[1], "me") == 0) {
        parse_vars(argc, argv, 5);
        return run_me(lib, argv[3], atol(argv[4]));
    }
    if (strcmp(argv[1], "cs") == 0 && argc >= 6) {
        parse_vars(argc, argv, 6);
        return run_cs(lib, argv[3], atol(argv[4]), atof(argv[5]));
    }
    die("unknown mode %s", argv[1]);
    return 1;
}
