"""The C shim linked into every generated acados solver: one call per solve.

The Python side passes flat numpy buffers (x̂, the stage parameters, the starting point,
δ) and gets the solution, the multipliers and the statistics back in the same call, so
the harness costs one ctypes call and a few numpy copies per solve (acados' own Python
wrapper makes one ctypes call per stage and field). ``MODEL`` is replaced by the
generated model's name, ``MACRO`` by its upper-case form (the header's macros). Layout of the statistics vector: see :data:`STAT_FIELDS`.
"""

STAT_FIELDS = ("status", "sqp_iter", "time_tot", "time_lin", "time_qp", "time_qp_solver_call", "time_reg",
               "res_stat", "res_eq", "res_ineq", "res_comp", "qp_iter", "wall", "calls")

SHIM_C = r"""
#include <stdlib.h>
#include <string.h>
#include <math.h>
#include <time.h>
#include "acados_c/ocp_nlp_interface.h"
#include "acados_solver_MODEL.h"

typedef struct {
    MODEL_solver_capsule *cap;
    ocp_nlp_config *config;
    ocp_nlp_dims *dims;
    ocp_nlp_in *in;
    ocp_nlp_out *out;
    ocp_nlp_solver *solver;
    void *opts;
    int N, nx, nu, np, max_iter, rti;
    int *nlam;
} mompc_handle;

static double mompc_now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double) ts.tv_sec + 1e-9 * (double) ts.tv_nsec;
}

/* dims: N, nx, nu, np, max_iter, rti, then nlam_0 ... nlam_N */
void *mompc_create(int *dims) {
    mompc_handle *h = calloc(1, sizeof(mompc_handle));
    h->cap = MODEL_acados_create_capsule();
    if (MODEL_acados_create(h->cap) != 0) {
        MODEL_acados_free_capsule(h->cap);
        free(h);
        return NULL;
    }
    h->config = MODEL_acados_get_nlp_config(h->cap);
    h->dims = MODEL_acados_get_nlp_dims(h->cap);
    h->in = MODEL_acados_get_nlp_in(h->cap);
    h->out = MODEL_acados_get_nlp_out(h->cap);
    h->solver = MODEL_acados_get_nlp_solver(h->cap);
    h->opts = MODEL_acados_get_nlp_opts(h->cap);
    h->N = MACRO_N;
    h->nx = MACRO_NX;
    h->nu = MACRO_NU;
    h->np = MACRO_NP;
    h->max_iter = dims[4];
    h->rti = dims[5];
    h->nlam = calloc(h->N + 1, sizeof(int));
    for (int k = 0; k <= h->N; k++)
        h->nlam[k] = ocp_nlp_dims_get_from_attr(h->config, h->dims, h->out, k, "lam");
    dims[0] = h->N; dims[1] = h->nx; dims[2] = h->nu; dims[3] = h->np;
    for (int k = 0; k <= h->N; k++) dims[6 + k] = h->nlam[k];
    return h;
}

void mompc_free(void *handle) {
    mompc_handle *h = handle;
    if (!h) return;
    MODEL_acados_free(h->cap);
    MODEL_acados_free_capsule(h->cap);
    free(h->nlam);
    free(h);
}

/* One solve. x (N+1)*nx, u N*nu, pi N*nx, lam sum(nlam): the start (and, on return, the
   solution); par (N+1)*np; uh_e the upper bounds of the terminal nonlinear constraints.
   time_limit > 0: one SQP iteration per acados call, stopping once past the limit
   (returns 100 = timeout). stats: see STAT_FIELDS. */
int mompc_solve(void *handle, const double *x0, const double *par, double *x, double *u, double *pi, double *lam,
                int warm_duals, const double *uh_e, int nh_e, double time_limit, double *stats) {
    mompc_handle *h = handle;
    double t0 = mompc_now();
    int N = h->N, nx = h->nx, nu = h->nu, np = h->np;
    ocp_nlp_constraints_model_set(h->config, h->dims, h->in, 0, "lbx", (void *) x0);
    ocp_nlp_constraints_model_set(h->config, h->dims, h->in, 0, "ubx", (void *) x0);
    if (nh_e > 0)
        ocp_nlp_constraints_model_set(h->config, h->dims, h->in, N, "uh", (void *) uh_e);
    for (int k = 0; k <= N; k++) {
        MODEL_acados_update_params(h->cap, k, (double *) par + k * np, np);
        ocp_nlp_out_set(h->config, h->dims, h->out, k, "x", x + k * nx);
        if (k < N) ocp_nlp_out_set(h->config, h->dims, h->out, k, "u", u + k * nu);
    }
    double *l = lam;
    for (int k = 0; k <= N; k++) {
        if (k < N) ocp_nlp_out_set(h->config, h->dims, h->out, k, "pi", pi + k * nx);
        ocp_nlp_out_set(h->config, h->dims, h->out, k, "lam", l);
        l += h->nlam[k];
    }
    (void) warm_duals;  /* the caller passes zeros for a cold start */
    int status, iters = 0, calls = 0, qp_iter = 0, it;
    double tot = 0, lin = 0, qp = 0, qpc = 0, reg = 0, v;
    int chunked = time_limit > 0 && !h->rti;
    if (chunked) {
        int one = 1;
        ocp_nlp_solver_opts_set(h->config, h->opts, "max_iter", &one);
    }
    for (;;) {
        status = MODEL_acados_solve(h->cap);
        calls++;
        ocp_nlp_get(h->config, h->solver, "sqp_iter", &it); iters += it;
        ocp_nlp_get(h->config, h->solver, "time_tot", &v); tot += v;
        ocp_nlp_get(h->config, h->solver, "time_lin", &v); lin += v;
        ocp_nlp_get(h->config, h->solver, "time_qp", &v); qp += v;
        ocp_nlp_get(h->config, h->solver, "time_qp_solver_call", &v); qpc += v;
        ocp_nlp_get(h->config, h->solver, "time_reg", &v); reg += v;
        if (!chunked || status != 2) break;           /* 2: ACADOS_MAXITER, one iteration done */
        if (iters >= h->max_iter) break;
        if (mompc_now() - t0 > time_limit) { status = 100; break; }
    }
    if (chunked) ocp_nlp_solver_opts_set(h->config, h->opts, "max_iter", &h->max_iter);
    if (time_limit > 0 && status != 100 && mompc_now() - t0 > time_limit) status = 100;
    for (int k = 0; k <= N; k++) {
        ocp_nlp_out_get(h->config, h->dims, h->out, k, "x", x + k * nx);
        if (k < N) ocp_nlp_out_get(h->config, h->dims, h->out, k, "u", u + k * nu);
    }
    l = lam;
    for (int k = 0; k <= N; k++) {
        if (k < N) ocp_nlp_out_get(h->config, h->dims, h->out, k, "pi", pi + k * nx);
        ocp_nlp_out_get(h->config, h->dims, h->out, k, "lam", l);
        l += h->nlam[k];
    }
    stats[0] = status; stats[1] = iters; stats[2] = tot; stats[3] = lin; stats[4] = qp; stats[5] = qpc;
    stats[6] = reg;
    if (h->rti) {
        stats[7] = stats[8] = stats[9] = stats[10] = NAN;
    } else {
        ocp_nlp_get(h->config, h->solver, "res_stat", &stats[7]);
        ocp_nlp_get(h->config, h->solver, "res_eq", &stats[8]);
        ocp_nlp_get(h->config, h->solver, "res_ineq", &stats[9]);
        ocp_nlp_get(h->config, h->solver, "res_comp", &stats[10]);
    }
    stats[11] = qp_iter;
    stats[12] = mompc_now() - t0;
    stats[13] = calls;
    return status;
}
"""
