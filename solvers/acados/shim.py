"""The C shim linked into every generated acados solver: one call per solve.

The Python side copies the solve's inputs (x̂, the stage parameters, the guess and its
multipliers, δ) into flat numpy buffers bound once, and one call writes the start into
acados (parameters, scaling, accumulators, slacks and multipliers), solves, and maps the
solution back into an output buffer in the SolveResult's conventions (inputs unscaled,
multipliers signed and over σ, the objectives J_i evaluated by the OCP's compiled terms
function): the harness costs one ctypes call and a few numpy copies per solve (acados' own
Python wrapper makes one ctypes call per stage and field; the numpy work done in Python
before took a third of an RTI step). ``MODEL`` is replaced by the generated model's name,
``MACRO`` by its upper-case form (the header's macros). Layout of the statistics vector:
see :data:`STAT_FIELDS`; of the buffers: solvers/acados/solver.py (_Native).
"""

STAT_FIELDS = ("status", "sqp_iter", "time_tot", "time_lin", "time_qp", "time_qp_solver_call", "time_reg",
               "res_stat", "res_eq", "res_ineq", "res_comp", "wall", "calls", "finite")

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
   PYTHONUNBUFFERED). Unless verbose, C's stdout points at /dev/null while acados runs: where the C
   library lets the stream be reassigned (glibc, Apple's), by swapping the FILE, which costs no system
   call (the five of redirecting fd 1 were a tenth of an RTI step's overhead); elsewhere fd 1 itself. */
#if defined(__GLIBC__) || defined(__APPLE__)
static FILE *mompc_null = NULL;

static FILE *mompc_mute(void) {
    if (!mompc_null) mompc_null = fopen("/dev/null", "w");
    FILE *saved = stdout;
    if (mompc_null) stdout = mompc_null;
    return saved;
}

static void mompc_unmute(FILE *saved) {
    if (saved) stdout = saved;
}
#define MOMPC_MUTED FILE *
#define MOMPC_LOUD NULL
#else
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
#define MOMPC_MUTED int
#define MOMPC_LOUD (-1)
#endif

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

/* CasADi-generated functions (casadi_int: long long) of the OCP's objectives (solvers/acados/solver.py,
   _terms_functions), of (Z (N+1)·nz, U N·nu, P (N+1)·npar): terms -> (J no, the cumulative stage terms
   no·(N+1)), the accumulators' start; objectives -> J alone (half the work), at the solution. */
typedef int (*mompc_fun)(const double **arg, double **res, long long *iw, double *w, int mem);
typedef int (*mompc_fun_work)(long long *sz_arg, long long *sz_res, long long *sz_iw, long long *sz_w);

/* The buffers of every solve, bound once. x (N+1)*nx, u N*nu, pi N*nx, lam sum(nlam) hold the start and,
   after a solve, the iterate (acados' units: rows of nx = nz + nb, the model's input u / D); x0 (nx), par
   (N+1)*np; lbx_e, ubx_e (nbx_e entries; nbx_e = 0: left as built) the bounds on z_N and the accumulators;
   stats: see STAT_FIELDS. in: the solve's inputs P (N+1)*npar, w no, Z (N+1)*nz, U N*nu, lam_dyn (N+1)*nz,
   lam_u N*nu, lam_z (N+1)*nz, nu nb, delta nb; out: the result Z (N+1)*nz, U N*nu, J no, lam_dyn (N+1)*nz,
   lam_u N*nu, lam_z (N+1)*nz, nu nb (in the SolveResult's conventions, solvers/acados/solver.py); args:
   the call's arguments time_limit, max_iter, tol, σ, start (see mompc_run), written before each call (one
   pointer to pass costs less through ctypes than five numbers). */
typedef struct {
    mompc_handle *h;
    const double *args, *x0, *in, *m_scale, *D;
    double *par, *lbx_e, *ubx_e, *x, *u, *pi, *lam, *stats, *out;
    int nbx_e;
    /* The slacks t of the start, entry j = sign[j] * v + off[j], v = x[src] (src >= 0) or u[-1 - src]:
       acados measures its inequality residual and merit on t, so t must match the start. */
    const int *t_src;
    const double *t_sign;
    double *t_off, *t;
    /* layout: npar, no, nb, nm, nz, col_c, col_g, then up[nm], lo[nm], z_idx[nz], a0_lo[nb], t_acc_lo[nb],
       t_acc_up[nb], bounded[nb]: the signed multipliers m (lam_u, lam_dyn[0], lam_z at z_idx of its
       (N+1)*nz, ν) sit in lam at up (m > 0) and lo (m < 0); see solvers/acados/solver.py */
    int npar, no, nb, nm, nzs, col_c, col_g;
    const int *up, *lo, *z_idx, *a0_lo, *t_acc_lo, *t_acc_up, *bounded;
    mompc_fun terms, objectives;
    const double **arg;
    double **res, *w, *m, *Zs, *Js, *cum;
    long long *iw;
    /* The parameters a solve changes (p, c; for the bounded objectives g, p_k+1), updated alone once all have
       been (the weights W are written once: copying all np into each of acados' functions of each stage was
       a quarter of the shim's time) */
    int *pidx, npidx, params_set;
    double *pval;
} mompc_buffers;

void mompc_unbind(void *buffers) {
    mompc_buffers *b = buffers;
    if (!b) return;
    free(b->arg); free(b->res); free(b->iw); free(b->w); free(b->m); free(b->Zs); free(b->Js); free(b->cum);
    free(b->pidx); free(b->pval);
    free(b);
}

void *mompc_bind(void *handle, const double *x0, double *par, double *x, double *u, double *pi, double *lam,
                 double *lbx_e, double *ubx_e, int nbx_e, double *stats,
                 const int *t_src, const double *t_sign, double *t_off, double *t,
                 const int *layout, const double *m_scale, const double *D, const double *in, double *out,
                 const double *args, void *terms, void *objectives, void *works) {
    mompc_handle *h = handle;
    mompc_buffers *b = calloc(1, sizeof(mompc_buffers));
    if (!b) return NULL;
    b->h = h; b->args = args;
    b->t_src = t_src; b->t_sign = t_sign; b->t_off = t_off; b->t = t;
    b->x0 = x0; b->par = par; b->x = x; b->u = u; b->pi = pi; b->lam = lam;
    b->lbx_e = lbx_e; b->ubx_e = ubx_e; b->nbx_e = nbx_e; b->stats = stats;
    b->in = in; b->out = out; b->m_scale = m_scale; b->D = D;
    b->npar = layout[0]; b->no = layout[1]; b->nb = layout[2]; b->nm = layout[3]; b->nzs = layout[4];
    b->col_c = layout[5]; b->col_g = layout[6];
    b->up = layout + 7; b->lo = b->up + b->nm; b->z_idx = b->lo + b->nm; b->a0_lo = b->z_idx + b->nzs;
    b->t_acc_lo = b->a0_lo + b->nb; b->t_acc_up = b->t_acc_lo + b->nb; b->bounded = b->t_acc_up + b->nb;
    b->terms = (mompc_fun) terms;
    b->objectives = (mompc_fun) objectives;
    long long sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0;
    for (int i = 0; i < 2; i++) {  /* the larger of the two functions' work sizes */
        long long a = 0, r = 0, iw = 0, w = 0;
        ((mompc_fun_work *) works)[i](&a, &r, &iw, &w);
        if (a > sz_arg) sz_arg = a;
        if (r > sz_res) sz_res = r;
        if (iw > sz_iw) sz_iw = iw;
        if (w > sz_w) sz_w = w;
    }
    int nz = h->nx - b->nb;
    b->arg = calloc(sz_arg > 3 ? sz_arg : 3, sizeof(double *));
    b->res = calloc(sz_res > 2 ? sz_res : 2, sizeof(double *));
    b->iw = calloc(sz_iw > 1 ? sz_iw : 1, sizeof(long long));
    b->w = calloc(sz_w > 1 ? sz_w : 1, sizeof(double));
    b->m = calloc(b->nm > 1 ? b->nm : 1, sizeof(double));
    b->Zs = calloc((h->N + 1) * nz, sizeof(double));
    b->Js = calloc(b->no, sizeof(double));
    b->cum = calloc((h->N + 1) * b->no, sizeof(double));
    b->pidx = calloc(h->np, sizeof(int));
    b->pval = calloc(h->np, sizeof(double));
    if (b->pidx) {
        int n = 0;
        for (int i = 0; i < b->npar; i++) b->pidx[n++] = i;
        for (int i = 0; i < b->no; i++) b->pidx[n++] = b->col_c + i;
        if (b->nb) {
            for (int i = 0; i < b->nb; i++) b->pidx[n++] = b->col_g + i;
            for (int i = 0; i < b->npar; i++) b->pidx[n++] = h->np - b->npar + i;
        }
        b->npidx = n;
    }
    if (!b->arg || !b->res || !b->iw || !b->w || !b->m || !b->Zs || !b->Js || !b->cum || !b->pidx || !b->pval) {
        mompc_unbind(b);
        return NULL;
    }
    return b;
}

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

/* max(v, 0) as numpy's maximum: NaN kept */
static double mompc_pos(double v) { return v > 0.0 || v != v ? v : 0.0; }

static void mompc_call(mompc_buffers *b, mompc_fun f, const double *Z, const double *U, const double *P, double *J) {
    b->arg[0] = Z; b->arg[1] = U; b->arg[2] = P;
    b->res[0] = J; b->res[1] = b->cum;
    f(b->arg, b->res, b->iw, b->w, 0);
}

/* The start from the inputs (in): parameters (p, σ c, and for the bounded objectives g = σ, p_k+1), the
   primal start in acados' units (z_0 = x̂, v = u / D, the accumulators a = σ × J_j's cumulative terms at
   the start), the bounds σ δ_j and their slacks' offsets, and, warm, the multipliers (pi = −σ lam_dyn,
   lam from m × scale × σ, the accumulators' pi = ν); each operation in the order numpy made it. */
static void mompc_start(mompc_handle *h, mompc_buffers *b, double sigma, int warm) {
    int N = h->N, nx = h->nx, nu = h->nu, np = h->np, nb = b->nb, nz = nx - nb, npar = b->npar, no = b->no;
    const double *P = b->in, *w = P + (N + 1) * npar, *Z = w + no, *U = Z + (N + 1) * nz;
    const double *ld = U + N * nu, *lu = ld + (N + 1) * nz, *lz = lu + N * nu, *nu0 = lz + (N + 1) * nz;
    const double *delta = nu0 + nb;
    double *par = b->par, *x = b->x, *u = b->u, *pi = b->pi, *lam = b->lam, *m = b->m;
    for (int k = 0; k <= N; k++) {
        for (int i = 0; i < npar; i++) par[k * np + i] = P[k * npar + i];
        for (int i = 0; i < no; i++) par[k * np + b->col_c + i] = w[i] * sigma;
        for (int i = 0; i < nz; i++) x[k * nx + i] = k ? Z[k * nz + i] : b->x0[i];
    }
    for (int k = 0; k < N; k++)
        for (int i = 0; i < nu; i++) u[k * nu + i] = U[k * nu + i] / b->D[i];
    if (nb) {  /* the accumulators, their scale g = σ and their bounds in acados' units (then acados' ν is ours) */
        double *Zs = b->Zs;
        for (int k = 0; k <= N; k++)
            for (int i = 0; i < nz; i++) Zs[k * nz + i] = x[k * nx + i];
        mompc_call(b, b->terms, Zs, U, P, b->Js);
        for (int k = 0; k <= N; k++)
            for (int j = 0; j < nb; j++) {
                double a = k == N ? b->Js[b->bounded[j]] : b->cum[k * no + b->bounded[j]];  /* a_N: J_j */
                x[k * nx + nz + j] = a * sigma;
                par[k * np + b->col_g + j] = sigma;
            }
        for (int k = 0; k < N; k++)
            for (int i = 0; i < npar; i++) par[k * np + np - npar + i] = P[(k + 1) * npar + i];
        for (int j = 0; j < nb; j++) {
            double d = sigma * delta[j];
            b->ubx_e[b->nbx_e - nb + j] = d;
            b->lbx_e[b->nbx_e - nb + j] = -fabs(d);  /* J_j ≥ −|δ_j|: never active (a far bound stalls HPIPM) */
            b->t_off[b->t_acc_lo[j]] = fabs(d);
            b->t_off[b->t_acc_up[j]] = d;
        }
    }
    int nlam = 0;
    for (int k = 0; k <= N; k++) nlam += h->nlam[k];
    memset(lam, 0, sizeof(double) * nlam);
    if (!warm) {
        memset(pi, 0, sizeof(double) * N * nx);
        return;
    }
    for (int k = 0; k < N; k++)
        for (int i = 0; i < nz; i++) pi[k * nx + i] = ld[(k + 1) * nz + i] * -sigma;
    int j = 0;
    for (int i = 0; i < N * nu; i++) m[j++] = lu[i];
    for (int i = 0; i < nz; i++) m[j++] = ld[i];
    for (int i = 0; i < b->nzs; i++) m[j++] = lz[b->z_idx[i]];
    for (int i = 0; i < nb; i++) m[j++] = nu0[i] / sigma;  /* over σ here, times σ below */
    for (int i = 0; i < b->nm; i++) {
        double v = m[i] * b->m_scale[i] * sigma;
        lam[b->up[i]] = mompc_pos(v);
        lam[b->lo[i]] = mompc_pos(-v);
    }
    if (nb) {
        for (int k = 0; k < N; k++)  /* the accumulators' dynamics multipliers are ν along the horizon */
            for (int i = 0; i < nb; i++) pi[k * nx + nz + i] = nu0[i];
        /* a_0's lower bounds: else the start's stationarity residual is ν */
        for (int i = 0; i < nb; i++) lam[b->a0_lo[i]] = mompc_pos(pi[nz + i]);
    }
}

/* The iterate in the buffers, mapped back into out (see mompc_buffers), J_i at it, and stats "finite". */
static void mompc_result(mompc_handle *h, mompc_buffers *b, double sigma) {
    int N = h->N, nx = h->nx, nu = h->nu, nb = b->nb, nz = nx - nb, no = b->no;
    double *Z = b->out, *U = Z + (N + 1) * nz, *J = U + N * nu, *ld = J + no, *lu = ld + (N + 1) * nz;
    double *lz = lu + N * nu, *nuo = lz + (N + 1) * nz, *m = b->m;
    const double *x = b->x, *u = b->u, *pi = b->pi, *lam = b->lam;
    for (int k = 0; k <= N; k++)
        for (int i = 0; i < nz; i++) Z[k * nz + i] = x[k * nx + i];
    for (int k = 0; k < N; k++)
        for (int i = 0; i < nu; i++) U[k * nu + i] = u[k * nu + i] * b->D[i];
    for (int i = 0; i < b->nm; i++) m[i] = (lam[b->up[i]] - lam[b->lo[i]]) / b->m_scale[i] / sigma;
    for (int i = 0; i < N * nu; i++) lu[i] = m[i];
    for (int i = 0; i < nz; i++) ld[i] = m[N * nu + i];
    for (int k = 0; k < N; k++)
        for (int i = 0; i < nz; i++) ld[(k + 1) * nz + i] = pi[k * nx + i] / -sigma;
    memset(lz, 0, sizeof(double) * (N + 1) * nz);
    for (int i = 0; i < b->nzs; i++) lz[b->z_idx[i]] = m[N * nu + nz + i];
    for (int i = 0; i < nb; i++) nuo[i] = m[b->nm - nb + i] * sigma;
    mompc_call(b, b->objectives, Z, U, b->in, J);
    double sum = 0.0;
    for (int i = 0; i < no; i++) sum += J[i];
    b->stats[13] = isfinite(sum) ? 1.0 : 0.0;
}

/* One solve from the bound buffers, with args (time_limit, max_iter, tol, σ, start): acados' max_iter and
   its four tolerances set to tol; start & 1: the start from the inputs first (& 2: with the guess'
   multipliers; see mompc_start), else the iterate the buffers hold. time_limit > 0: one SQP iteration per
   acados call, stopping once past the limit (status 100: timeout). The result mapped back (mompc_result).
   Returns acados' status. */
int mompc_run(void *buffers) {
    mompc_buffers *b = buffers;
    mompc_handle *h = b->h;
    double t0 = mompc_now();
    double time_limit = b->args[0], tol = b->args[2], sigma = b->args[3];
    int max_iter = (int) b->args[1], start = (int) b->args[4];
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
    if (start & 1) mompc_start(h, b, sigma, start & 2);
    int N = h->N, nx = h->nx, nu = h->nu, np = h->np;
    double *x = b->x, *u = b->u, *pi = b->pi, *lam = b->lam, *stats = b->stats;
    ocp_nlp_constraints_model_set(h->config, h->dims, h->in, 0, "lbx", (void *) b->x0);
    ocp_nlp_constraints_model_set(h->config, h->dims, h->in, 0, "ubx", (void *) b->x0);
    if (b->nbx_e > 0) {
        ocp_nlp_constraints_model_set(h->config, h->dims, h->in, N, "lbx", (void *) b->lbx_e);
        ocp_nlp_constraints_model_set(h->config, h->dims, h->in, N, "ubx", (void *) b->ubx_e);
    }
    for (int k = 0; k <= N; k++) {
        const double *p = b->par + k * np;
        if (b->params_set) {
            for (int i = 0; i < b->npidx; i++) b->pval[i] = p[b->pidx[i]];
            MODEL_acados_update_params_sparse(h->cap, k, b->pidx, b->pval, b->npidx);
        } else {
            MODEL_acados_update_params(h->cap, k, (double *) p, np);
        }
        ocp_nlp_out_set(h->config, h->dims, h->out, k, "x", x + k * nx);
        if (k < N) ocp_nlp_out_set(h->config, h->dims, h->out, k, "u", u + k * nu);
    }
    b->params_set = 1;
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
    MOMPC_MUTED muted = h->verbose ? MOMPC_LOUD : mompc_mute();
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
    stats[12] = calls;
    mompc_result(h, b, sigma);
    stats[11] = mompc_now() - t0;
    return status;
}
"""
