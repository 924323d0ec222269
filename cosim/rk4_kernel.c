/* Fixed-step classical RK4 over an FMI 3.0 or FMI 2.0 Model-Exchange FMU, one communication step per call
 * (fmi3SetTime / fmi2SetTime, ...SetContinuousStates, fmi3GetContinuousStateDerivatives / fmi2GetDerivatives
 * have the same signatures and status codes in both versions).
 *
 * The co-simulation master (cosim/fmu_plant.py) loads and instantiates the FMU
 * with fmpy and passes the FMU's own function pointers here, so that the
 * 4 * n_sub derivative evaluations of one 1 ms step cost one Python call.
 * Inputs are held constant over the step (zero-order hold of the controller).
 *
 * x (n_x) is the state at t0 on entry and at t0 + h on exit; work holds 5 * n_x
 * doubles. On exit the FMU holds time t0 + h and state x, so its outputs can be
 * read directly. Returns the first FMI status > Warning, or 0.
 */
#include <stddef.h>

typedef int (*set_time_t)(void *, double);
typedef int (*set_states_t)(void *, const double *, size_t);
typedef int (*get_derivatives_t)(void *, double *, size_t);

static int eval(void *inst, set_time_t set_time, set_states_t set_states, get_derivatives_t get_der,
                double t, const double *x, double *dx, size_t n) {
    int s = set_time(inst, t);
    if (s > 1) return s;
    s = set_states(inst, x, n);
    if (s > 1) return s;
    s = get_der(inst, dx, n);
    return s > 1 ? s : 0;
}

int me_rk4_step(void *inst, void *set_time_p, void *set_states_p, void *get_der_p,
                  double t0, double h, int n_sub, double *x, size_t n, double *work) {
    set_time_t set_time = (set_time_t)set_time_p;
    set_states_t set_states = (set_states_t)set_states_p;
    get_derivatives_t get_der = (get_derivatives_t)get_der_p;
    double *k1 = work, *k2 = work + n, *k3 = work + 2 * n, *k4 = work + 3 * n, *xs = work + 4 * n;
    double dt = h / n_sub;
    int s;
    for (int j = 0; j < n_sub; ++j) {
        double t = t0 + j * dt;
        if ((s = eval(inst, set_time, set_states, get_der, t, x, k1, n))) return s;
        for (size_t i = 0; i < n; ++i) xs[i] = x[i] + 0.5 * dt * k1[i];
        if ((s = eval(inst, set_time, set_states, get_der, t + 0.5 * dt, xs, k2, n))) return s;
        for (size_t i = 0; i < n; ++i) xs[i] = x[i] + 0.5 * dt * k2[i];
        if ((s = eval(inst, set_time, set_states, get_der, t + 0.5 * dt, xs, k3, n))) return s;
        for (size_t i = 0; i < n; ++i) xs[i] = x[i] + dt * k3[i];
        if ((s = eval(inst, set_time, set_states, get_der, t + dt, xs, k4, n))) return s;
        for (size_t i = 0; i < n; ++i) x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    s = set_time(inst, t0 + h);
    if (s > 1) return s;
    s = set_states(inst, x, n);
    return s > 1 ? s : 0;
}
