"""The C shim linked into every generated acados solver: one call per solve.

The Python side passes flat numpy buffers (x̂, the stage parameters, the starting point,
δ) and gets the solution, the multipliers and the statistics back in the same call, so
the harness costs one ctypes call and a few numpy copies per solve (acados' own Python
wrapper makes one ctypes call per stage and field). ``MODEL`` is replaced by the
generated model's name, ``MACRO`` by its upper-case form (the header's macros). Layout of the
statistics vector: see :data:`STAT_FIELDS`.
"""

STAT_FIELDS = ("status", "sqp_iter", "time_tot", "time_lin", "time_qp", "time_qp_solver_call", "time_reg",
               "res_stat", "res_eq", "res_ineq", "res_comp", "wall", "calls")

SHIM_C = r"""
#include <stdlib.h>
#include <string.h>
#include <math.h>
#include <time.h>
#include <stdio.h>
#include <unistd.h>
#include <fcntl.h>
#include "acados_c/ocp_nlp_interface.h"
#include "acados_solver_MODEL.h"

#ifndef MOMPC_CHUNK
#define MOMPC_CHUNK 2  /* SQP iterations per acados call under a time limit */
#endif

typedef struct {
    MODEL_solver_capsule *cap;
    ocp_nlp_config *config;
    ocp_nlp_dims *dims;
    ocp_nlp_in *in;
    ocp_nlp_out *out;
    ocp_nlp_solver *solver;
    void *opts;
    int N, nx, nu, np, max_iter, rti, verbose;
    double tol;
    int *nlam;
} mompc_handle;

/* acados prints its failures ("QP solver returned error status …") with printf, which would
   land in the middle of the caller's stdout (JSON, CSV; and C's stdout is unbuffered under
   PYTHONUNBUFFERED). Unless verbose, fd 1 points at /dev/null while acados runs. */
static int mompc_null = -1;

static int mompc_mute(void) {
    fflush(stdout);
    if (mompc_null < 0) mompc_null = open("/dev/null", O_WRONLY | O_CLOEXEC);
    if (mompc_null < 0) return -1;
    int saved = dup(1);
    if (saved >= 0) dup2(mompc_null, 1);
    return saved;
}

static void mompc_unmute(int saved) {
    if (saved < 0) return;
    fflush(stdout);
    dup2(saved, 1);
    close(saved);
}

static double mompc_now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double) ts.tv_sec + 1e-9 * (double) ts.tv_nsec;
}

/* dims: N, nx, nu, np, max_iter, rti, then nlam_0 ... nlam_N, then verbose */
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
    h->max_iter = -1;  /* set by the first run */
    h->tol = -1.0;
    h->rti = dims[5];
    h->verbose = dims[6 + MACRO_N + 1];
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

/* The buffers of every solve, bound once: x (N+1)*nx, u N*nu, pi N*nx, lam sum(nlam) hold the
   start and, after a solve, the solution; x0 (nx), par (N+1)*np; lbx_e, ubx_e (nbx_e entries;
   nbx_e = 0: left as built) the bounds on z_N and the accumulators; stats: see STAT_FIELDS. */
typedef struct {
    const double *x0, *par, *lbx_e, *ubx_e;
    double *x, *u, *pi, *lam, *stats;
    int nbx_e;
    /* The slacks t of the start, entry j = sign[j] * v + off[j], v = x[src] (src >= 0) or u[-1 - src]:
       acados measures its inequality residual and merit on t, so t must match the start. */
    const int *t_src;
    const double *t_sign, *t_off;
    double *t;
} mompc_buffers;

void *mompc_bind(void *handle, const double *x0, const double *par, double *x, double *u, double *pi, double *lam,
                 const double *lbx_e, const double *ubx_e, int nbx_e, double *stats,
                 const int *t_src, const double *t_sign, const double *t_off, double *t) {
    mompc_buffers *b = calloc(1, sizeof(mompc_buffers));
    (void) handle;
    b->t_src = t_src; b->t_sign = t_sign; b->t_off = t_off; b->t = t;
    b->x0 = x0; b->par = par; b->x = x; b->u = u; b->pi = pi; b->lam = lam;
    b->lbx_e = lbx_e; b->ubx_e = ubx_e; b->nbx_e = nbx_e; b->stats = stats;
    return b;
}

void mompc_unbind(void *buffers) { free(buffers); }

/* After a run: how many of its last acados call's final SQP steps were short (the line search's alpha < 1),
   counted back from the last one, and (*steps) that call's steps: where a merit-backtracking solve ends at
   max_iter, whether it crept. */
int mompc_short_steps(void *handle, int *steps) {
    mompc_handle *h = handle;
    int iters = 0, m = 0, n = 0, count = 0;
    ocp_nlp_get(h->config, h->solver, "sqp_iter", &iters);
    ocp_nlp_get(h->config, h->solver, "stat_m", &m);
    ocp_nlp_get(h->config, h->solver, "stat_n", &n);
    int rows = iters + 1 < m ? iters + 1 : m;
    *steps = rows - 1;
    if (rows < 2 || n < 7) return 0;
    /* acados' layout: column-major, rows x (1 + stat_n), column 7 the step alpha of the iteration before */
    double *stat = malloc(sizeof(double) * rows * (n + 1));
    if (!stat) return 0;
    ocp_nlp_get(h->config, h->solver, "statistics", stat);
    for (int i = rows - 1; i >= 1 && stat[i + 7 * rows] < 1.0; i--) count++;
    free(stat);
    return count;
}

/* on = 1: FIXED_STEP (steps of the built step_length), 0: MERIT_BACKTRACKING, for the runs that follow:
   the continuation of a merit-backtracking solve that crept to max_iter (solvers/acados/solver.py). */
void mompc_full_step(void *handle, int on) {
    mompc_handle *h = handle;
    char *globalization = on ? "fixed_step" : "merit_backtracking";
    ocp_nlp_solver_opts_set(h->config, h->opts, "globalization", globalization);
}

/* One solve from the bound buffers, with acados' max_iter and its four tolerances set to tol.
   time_limit > 0: one SQP iteration per acados call, stopping
   once past the limit (status 100: timeout). Returns acados' status. */
int mompc_run(void *handle, void *buffers, double time_limit, int max_iter, double tol) {
    mompc_handle *h = handle;
    if (!h->rti && max_iter != h->max_iter) {
        h->max_iter = max_iter;
        ocp_nlp_solver_opts_set(h->config, h->opts, "max_iter", &max_iter);
    }
    if (!h->rti && tol != h->tol) {
        h->tol = tol;
        ocp_nlp_solver_opts_set(h->config, h->opts, "tol_stat", &tol);
        ocp_nlp_solver_opts_set(h->config, h->opts, "tol_eq", &tol);
        ocp_nlp_solver_opts_set(h->config, h->opts, "tol_ineq", &tol);
        ocp_nlp_solver_opts_set(h->config, h->opts, "tol_comp", &tol);
    }
    mompc_buffers *b = buffers;
    double t0 = mompc_now();
    int N = h->N, nx = h->nx, nu = h->nu, np = h->np;
    double *x = b->x, *u = b->u, *pi = b->pi, *lam = b->lam, *stats = b->stats;
    ocp_nlp_constraints_model_set(h->config, h->dims, h->in, 0, "lbx", (void *) b->x0);
    ocp_nlp_constraints_model_set(h->config, h->dims, h->in, 0, "ubx", (void *) b->x0);
    if (b->nbx_e > 0) {
        ocp_nlp_constraints_model_set(h->config, h->dims, h->in, N, "lbx", (void *) b->lbx_e);
        ocp_nlp_constraints_model_set(h->config, h->dims, h->in, N, "ubx", (void *) b->ubx_e);
    }
    for (int k = 0; k <= N; k++) {
        MODEL_acados_update_params(h->cap, k, (double *) b->par + k * np, np);
        ocp_nlp_out_set(h->config, h->dims, h->out, k, "x", x + k * nx);
        if (k < N) ocp_nlp_out_set(h->config, h->dims, h->out, k, "u", u + k * nu);
    }
    double *l = lam, *t = b->t;
    for (int j = 0, n = 0; n <= N; n++) {
        for (int e = 0; e < h->nlam[n]; e++, j++) {
            int src = b->t_src[j];
            t[j] = b->t_sign[j] * (src >= 0 ? x[src] : u[-1 - src]) + b->t_off[j];
        }
    }
    for (int k = 0; k <= N; k++) {
        if (k < N) ocp_nlp_out_set(h->config, h->dims, h->out, k, "pi", pi + k * nx);
        ocp_nlp_out_set(h->config, h->dims, h->out, k, "lam", l);
        ocp_nlp_out_set(h->config, h->dims, h->out, k, "t", t);
        l += h->nlam[k];
        t += h->nlam[k];
    }
    int status, iters = 0, calls = 0, it;
    double tot = 0, lin = 0, qp = 0, qpc = 0, reg = 0, v;
    int chunked = time_limit > 0 && !h->rti;
    if (chunked) {
        int chunk = MOMPC_CHUNK;
        ocp_nlp_solver_opts_set(h->config, h->opts, "max_iter", &chunk);
    }
    int muted = h->verbose ? -1 : mompc_mute();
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
    mompc_unmute(muted);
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
    stats[11] = mompc_now() - t0;
    stats[12] = calls;
    return status;
}
"""
