/*
 * icndm_rti.c -- the compiled RTI step (template of icndm_mpc.control.compiled; read icndm_rti.h).
 *
 * The same sample as icndm_mpc.control.rti.RTIController.step (MPCBase.step): the prediction
 * of the measurement and the plausibility screen, the disturbance estimate, the delay
 * prediction with the last command (re-projected when the circle shrank), warm start (the
 * previous solution shifted), linearisation and QP assembly (icr_qp: CasADi-generated C), the
 * certified current tightening, OSQP's generated solver, the flagged fallback on a failed QP,
 * the projection onto the voltage circle.
 */
#ifndef _POSIX_C_SOURCE
#define _POSIX_C_SOURCE 199309L
#endif
#include <math.h>
#include <string.h>
#include <time.h>

#include "icndm_rti.h"
#include "osqp.h"
#include "icr_workspace.h"
#if ICNDM_RTI_DAQP
#include "api.h" /* DAQP, as the installed casadi package ships it (headers, static library) */
#include "utils.h"
/* DAQP's constants.h names its workspace fields NX, N_CONSTR, N_SIMPLE: not ours */
#undef NX
#undef N_CONSTR
#undef N_SIMPLE
#endif

typedef long long int icr_int; /* CasADi's casadi_int in the generated code */

int icr_qp(const double **arg, double **res, icr_int *iw, double *w, int mem);
int icr_F(const double **arg, double **res, icr_int *iw, double *w, int mem);

extern const double icr_Dz[ICR_NZ]; /* Ruiz scaling of the variables: z / limits = Dz z' */
extern const double icr_Ec_cur[ICNDM_RTI_N]; /* Ruiz scaling of the current-limit rows */

#define NX ICNDM_RTI_NX
#define NU ICNDM_RTI_NU
#define NE ICNDM_RTI_NE
#define N ICNDM_RTI_N
#define NUH (NU * N)
#define NXH (NX * N)

static icndm_rti_settings S;
#ifndef ICR_CYCLE
#define ICR_CYCLE 0.9 /* a full step above this fraction of the last one: halve the limit */
#endif
static int initialised = 0;
static double rho0;

static double u_last[NU], u_applied[NU], y_prev[NX], w_prev[NE], pred_next[NX], dist[NX];
static int have_prev, have_plan, plan_pos, failures, inject;
static double u_issued_radius = ICNDM_RTI_U_MAX; /* the circle u_last was issued within */
static int implausible_run, implausible_total;
static int reanchor_total; /* out-of-reach runs ended by accepting the measurement */
/* the screen of the exogenous inputs: last plausible w, samples since, run, total */
static double w_good[NE];
static int w_have, w_gap = 1, w_run, w_total;
static double cur_shift[N]; /* scaled shift of the current rows' upper bounds (tightening) */
static int tighten;
static double plan[NUH], plan_used[NUH]; /* scratch; that of the last solved QP */
static double zs[ICR_NZ], ys[ICR_NCON], xtp[NXH];
static int have_z;

/* icr_qp's buffers */
static double o_px[ICR_NNZ_P > 0 ? ICR_NNZ_P : 1], o_ax[ICR_NNZ_A], o_l[ICR_NCON],
    o_u[ICR_NCON], o_q[ICR_NZ], o_zws[ICR_NZ], o_yws[ICR_NCON],
    o_xl[ICNDM_RTI_CONDENSED ? NXH : 1];
static double o_G[ICNDM_RTI_CONDENSED ? NXH * NUH : 1], o_g[ICNDM_RTI_CONDENSED ? NXH : 1];
static icr_int qp_iw[ICR_QP_SZ_IW > 0 ? ICR_QP_SZ_IW : 1];
static double qp_w[ICR_QP_SZ_W > 0 ? ICR_QP_SZ_W : 1];
static icr_int f_iw[ICR_F_SZ_IW > 0 ? ICR_F_SZ_IW : 1];
static double f_w[ICR_F_SZ_W > 0 ? ICR_F_SZ_W : 1];

#if ICNDM_RTI_DAQP
/* The QP's CSC patterns and its layout for DAQP (icndm_rti_data.c; icndm_mpc.control.compiled.build
 * .daqp_layout): DAQP's variable j is the QP's perm[j] (iperm the inverse); QP row r is DAQP's
 * simple bound of variable row[r] if row[r] < ms, else its general row row[r]. */
extern const int icr_P_colptr[ICR_NZ + 1], icr_P_rowind[ICR_NNZ_P > 0 ? ICR_NNZ_P : 1];
extern const int icr_A_colptr[ICR_NZ + 1], icr_A_rowind[ICR_NNZ_A];
extern const int icr_dq_ms, icr_dq_perm[ICR_NZ], icr_dq_iperm[ICR_NZ], icr_dq_row[ICR_NCON];
/* icr_dq_reach[j]: the general rows (sorted by their first column) that column j of A R^-1
 * can touch are the first icr_dq_reach[j]; the others are zero there */
extern const int icr_dq_reach[ICR_NZ];
#define NZ ICR_NZ
#define NC ICR_NCON
/* The QP z'Hz / 2 + q'z, l <= A z <= u goes to DAQP in t = R z (H = R'R, R upper, in DAQP's
 * variable order): t't / 2 + (R^-T q)'t, l <= (A R^-1) t <= u, DAQP's "LDP" with an identity
 * Hessian; the active-set iterations are DAQP's own. A bound row on a variable that H does not
 * couple stays a bound on one t (t_j = R_jj z_j): a simple bound, at no cost in DAQP's updates.
 * The transformation (Cholesky factor, M = A R^-1, DAQP's row normalisation and shifted
 * bounds) is done here column by column, so that the compiler vectorises over the rows:
 * DAQP's own loops are latency-bound dot products (4x slower measured on this QP). The
 * workspace is written directly, so DAQP's types.h must describe the library as it was built
 * (casadi's: double precision, no SOFT_WEIGHTS); both come from the same casadi package. */
static double dq_R[NZ * NZ], dq_W[NZ * NZ], dq_rk[NZ];
static double dq_Ac[NZ * NC], dq_Mc[NZ * NC], dq_s[NC], dq_Mv[NC], dq_q[NZ], dq_coef[NZ];
static double dq_f[NZ], dq_M[NC * NZ], dq_t[NZ], dq_bu[NC], dq_bl[NC], dq_lam[NC], dq_sc[NC];
static int dq_sense[NC];
static DAQPProblem dq_qp = {NZ, NC, 0, (double *)0, dq_f, dq_M, dq_bu, dq_bl, dq_sense};
static DAQPWorkspace dq_work;
static int dq_ready, dq_cold = 1;

/* R (column-major upper, H = R'R) of icr_qp's upper triangle of H, in DAQP's order: 0 if H
 * is not positive definite. Right-looking: the trailing update runs down contiguous columns. */
static int dq_factor(void) {
    /* zeros first: the last factor's fill-in must not survive where P has no entry */
    memset(dq_W, 0, sizeof dq_W);
    for (int c = 0; c < NZ; ++c)
        for (int k = icr_P_colptr[c]; k < icr_P_colptr[c + 1]; ++k) {
            int i = icr_dq_iperm[icr_P_rowind[k]], j = icr_dq_iperm[c];
            dq_W[i < j ? j * NZ + i : i * NZ + j] = o_px[k]; /* upper, column-major */
        }
    for (int k = 0; k < NZ; ++k) {
        double d = dq_W[k * NZ + k], inv;
        if (!(d > 0.0)) return 0;
        d = sqrt(d);
        inv = 1.0 / d;
        dq_R[k * NZ + k] = d;
        for (int j = k + 1; j < NZ; ++j) dq_R[j * NZ + k] = dq_rk[j] = dq_W[j * NZ + k] * inv;
        for (int j = k + 1; j < NZ; ++j) {
            double *wj = dq_W + j * NZ, rkj = dq_rk[j];
            if (rkj == 0.0) continue; /* nothing to update (e.g. below an uncoupled slack) */
            for (int i = k + 1; i <= j; ++i) wj[i] -= dq_rk[i] * rkj;
        }
    }
    return 1;
}

/* This QP as DAQP's LDP: into dq_qp for setup_daqp (setup), else into DAQP's workspace;
 * EXIT_INFEASIBLE if a row's bounds cross (as DAQP's own update checks), else 0. */
static int dq_load(int setup) {
    const int ms = icr_dq_ms, ng = NC - icr_dq_ms;
    double *M = setup ? dq_M : dq_work.M, *v = setup ? dq_f : dq_work.v;
    /* A's general rows column-major (the pattern is fixed, so its zeros stay zero), the bound
     * rows' coefficients */
    for (int c = 0; c < NZ; ++c) {
        int j = icr_dq_iperm[c];
        for (int k = icr_A_colptr[c]; k < icr_A_colptr[c + 1]; ++k) {
            int d = icr_dq_row[icr_A_rowind[k]];
            if (d < ms) dq_coef[d] = o_ax[k];
            else dq_Ac[j * NC + (d - ms)] = o_ax[k];
        }
        dq_q[j] = o_q[c];
    }
    /* M = A R^-1, column j: (A_j - sum_{i<j} M_i R_ij) / R_jj, over the rows it can touch
     * (the rest of dq_Mc is never written: zero) */
    for (int j = 0; j < NZ; ++j) {
        double *mj = dq_Mc + j * NC, inv = 1.0 / dq_R[j * NZ + j];
        const int nj = icr_dq_reach[j];
        memcpy(mj, dq_Ac + j * NC, sizeof(double) * nj);
        for (int i = 0; i < j; ++i) {
            const double *mi = dq_Mc + i * NC;
            double rij = dq_R[j * NZ + i];
            const int ni = icr_dq_reach[i];
            if (rij != 0.0)
                for (int r = 0; r < ni; ++r) mj[r] -= mi[r] * rij;
        }
        for (int r = 0; r < nj; ++r) mj[r] *= inv;
    }
    /* v = R^-T q (forward) */
    for (int j = 0; j < NZ; ++j) {
        const double *rj = dq_R + j * NZ;
        double s = dq_q[j];
        for (int i = 0; i < j; ++i) s -= rj[i] * v[i];
        v[j] = s / rj[j];
    }
    /* bounds in DAQP's order; a bound row a z_j in [l, u] is t_j = f a z_j, f = R_jj / a:
     * t_j in [f l, f u], the ends swapped when f < 0 (a < 0); infinities stay infinite */
    for (int r = 0; r < NC; ++r) {
        int d = icr_dq_row[r];
        if (d < ms) {
            double f = dq_R[d * NZ + d] / dq_coef[d];
            double lf = o_l[r] <= -1e30 ? (f > 0.0 ? -1e30 : 1e30) : o_l[r] * f;
            double uf = o_u[r] >= 1e30 ? (f > 0.0 ? 1e30 : -1e30) : o_u[r] * f;
            dq_bl[d] = f > 0.0 ? lf : uf;
            dq_bu[d] = f > 0.0 ? uf : lf;
        } else {
            dq_bl[d] = o_l[r];
            dq_bu[d] = o_u[r];
        }
    }
    if (setup) { /* setup_daqp normalises and shifts itself */
        for (int r = 0; r < ng; ++r)
            for (int j = 0; j < NZ; ++j) M[r * NZ + j] = dq_Mc[j * NC + r];
        return 0;
    }
    /* DAQP's update_d for the simple bounds (Rinv = I: d = b + v) */
    for (int j = 0; j < ms; ++j) {
        dq_work.dupper[j] = dq_bu[j] + v[j];
        dq_work.dlower[j] = dq_bl[j] + v[j];
    }
    /* its normalize_M and update_d for the general rows: unit norm, d = (b + M v) scaling */
    memset(dq_s, 0, sizeof dq_s);
    memset(dq_Mv, 0, sizeof dq_Mv);
    for (int j = 0; j < NZ; ++j) {
        const double *mj = dq_Mc + j * NC;
        const int nj = icr_dq_reach[j];
        double vj = v[j];
        for (int r = 0; r < nj; ++r) {
            dq_s[r] += mj[r] * mj[r];
            dq_Mv[r] += mj[r] * vj;
        }
    }
    for (int r = 0; r < ng; ++r) {
        int d = ms + r;
        double sc;
        if (dq_s[r] < dq_work.settings->zero_tol) { /* a zero row: ignored, as DAQP does */
            dq_work.sense[d] = IMMUTABLE;
            sc = 1.0;
        } else {
            sc = 1.0 / sqrt(dq_s[r]);
        }
        dq_work.scaling[d] = sc;
        dq_sc[r] = sc;
        dq_work.dupper[d] = (dq_bu[d] + dq_Mv[r]) * sc;
        dq_work.dlower[d] = (dq_bl[d] + dq_Mv[r]) * sc;
    }
    /* DAQP's M (row-major), normalised: the entries left of a row's first column stay the
     * zeros the first QP wrote */
    for (int j = 0; j < NZ; ++j) {
        const double *mj = dq_Mc + j * NC;
        const int nj = icr_dq_reach[j];
        for (int r = 0; r < nj; ++r) M[r * NZ + j] = mj[r] * dq_sc[r];
    }
    /* as DAQP's update: crossed bounds are infeasible, equal ones an equality (kept active);
     * a row immutable last time (zero or equal) that is neither now is a free row again */
    for (int i = 0; i < NC; ++i) {
        double diff = dq_bu[i] - dq_bl[i];
        if (i >= ms && dq_s[i - ms] < dq_work.settings->zero_tol) continue;
        if (dq_work.sense[i] & IMMUTABLE) dq_work.sense[i] = 0;
        if (diff < -dq_work.settings->primal_tol) return EXIT_INFEASIBLE;
        if (diff < dq_work.settings->zero_tol) dq_work.sense[i] |= ACTIVE + IMMUTABLE;
    }
    return 0;
}

/* No inequality in the working set (immutable rows, zero or equality, keep their sense). */
static void dq_clear_working_set(void) {
    for (int i = 0; i < NC; ++i)
        if (!(dq_work.sense[i] & IMMUTABLE)) dq_work.sense[i] = 0;
}

/* Solve this QP with DAQP from the last working set (dq_cold: from none): its exit flag
 * (> 0 solved; EXIT_NONCONVEX if H is not positive definite), the solution into z and the
 * multipliers, in OSQP's convention, into y. */
static int dq_solve(double *z, double *y, int *iters) {
    DAQPResult r;
    int flag;
    *iters = 0;
    if (!dq_factor()) return EXIT_NONCONVEX;
    flag = dq_load(!dq_ready);
    if (flag < 0) {
        dq_cold = 1;
        return flag;
    }
    if (!dq_ready) {
        /* first QP: DAQP allocates its workspace and default settings (once) */
        memset(dq_sense, 0, sizeof dq_sense);
        dq_qp.ms = icr_dq_ms; /* (not a constant expression for the initialiser) */
        flag = setup_daqp(&dq_qp, &dq_work, (double *)0);
        if (flag < 0) return flag;
        dq_ready = 1;
    } else {
        if (dq_cold) dq_clear_working_set();
        reset_daqp_workspace(&dq_work);
        if (activate_constraints(&dq_work) < 0) {
            /* the old working set is degenerate for this QP: start from none but the
             * equalities (they must be in it); if they alone are degenerate, fail */
            dq_clear_working_set();
            reset_daqp_workspace(&dq_work);
            flag = activate_constraints(&dq_work);
            if (flag < 0) {
                dq_cold = 1;
                return flag;
            }
        }
    }
    dq_cold = 0;
    /* DAQP's loop runs iter_limit - 1 iterations: at most daqp_max_iter */
    dq_work.settings->iter_limit = S.daqp_max_iter + 1;
    r.x = dq_t;
    r.lam = dq_lam;
    daqp_solve(&r, &dq_work);
    *iters = r.iter;
    if (r.exitflag < 0) {
        dq_cold = 1;
        return r.exitflag;
    }
    /* z = R^-1 t (backward, column by column), back into the QP's order */
    for (int j = NZ - 1; j >= 0; --j) {
        const double *rj = dq_R + j * NZ;
        dq_t[j] /= rj[j];
        for (int i = 0; i < j; ++i) dq_t[i] -= rj[i] * dq_t[j];
    }
    for (int j = 0; j < NZ; ++j) z[icr_dq_perm[j]] = dq_t[j];
    /* the multipliers of the QP's rows (OSQP's sign: > 0 at an upper bound): DAQP returns
     * those of its rows before their normalisation; a bound row a z_j is t_j = R_jj z_j */
    for (int i = 0; i < NC; ++i) {
        int d = icr_dq_row[i];
        y[i] = d < icr_dq_ms ? dq_lam[d] * dq_R[d * NZ + d] / dq_coef[d] : dq_lam[d];
    }
    return r.exitflag;
}
#undef NZ
#undef NC
#endif

/* F(x, [u, w]) of the prediction model, without the disturbance. */
static int model_step(const double *x, const double *u, const double *w, double *out) {
    double uw[NU + NE];
    const double *arg[ICR_F_SZ_ARG > 2 ? ICR_F_SZ_ARG : 2];
    double *res[ICR_F_SZ_RES > 1 ? ICR_F_SZ_RES : 1];
    memcpy(uw, u, sizeof(double) * NU);
    memcpy(uw + NU, w, sizeof(double) * NE);
    arg[0] = x;
    arg[1] = uw;
    res[0] = out;
    return icr_F(arg, res, f_iw, f_w, 0);
}

/* Monotonic seconds (0 with -DICNDM_RTI_NO_TIMING, e.g. where there is no clock_gettime). */
static double now(void) {
#ifdef ICNDM_RTI_NO_TIMING
    return 0.0;
#else
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
#endif
}

static int all_finite(const double *v, int n) {
    for (int i = 0; i < n; ++i)
        if (!isfinite(v[i])) return 0;
    return 1;
}

void icndm_rti_fail_next(int n) { inject = n > 0 ? n : 0; }

void icndm_rti_reset(void) {
    memset(u_last, 0, sizeof u_last);
    memset(u_applied, 0, sizeof u_applied);
    memset(y_prev, 0, sizeof y_prev);
    memset(w_prev, 0, sizeof w_prev);
    memset(pred_next, 0, sizeof pred_next);
    memset(dist, 0, sizeof dist);
    memset(plan, 0, sizeof plan);
    memset(plan_used, 0, sizeof plan_used);
    memset(zs, 0, sizeof zs);
    memset(ys, 0, sizeof ys);
    memset(xtp, 0, sizeof xtp);
    have_prev = have_plan = plan_pos = failures = have_z = 0;
    implausible_run = implausible_total = 0;
    reanchor_total = 0;
    memset(w_good, 0, sizeof w_good);
    w_have = w_run = w_total = 0;
    w_gap = 1;
    u_issued_radius = ICNDM_RTI_U_MAX;
    /* a reset run must not inherit an adapted rho (the Python RTI sets OSQP up anew) */
    if (icr_solver.settings->rho != rho0) osqp_update_rho(&icr_solver, rho0);
#if ICNDM_RTI_DAQP
    dq_cold = 1; /* nor a working set */
#endif
}

int icndm_rti_init(const icndm_rti_settings *s) {
    OSQPSettings os;
    if (!s || s->disturbance_gain <= 0.0 || s->disturbance_gain > 1.0 ||
        !(s->disturbance_gain == s->disturbance_gain) || s->max_failures < 1 ||
        s->sqp_iterations < 0 || !(s->sqp_tol >= 0.0) || !(s->sqp_step_limit >= 0.0) ||
        s->osqp_eps_abs < 0.0 || s->osqp_eps_rel < 0.0 ||
        (s->osqp_eps_abs == 0.0 && s->osqp_eps_rel == 0.0) || s->osqp_max_iter < 1 ||
        s->daqp_max_iter < 1 ||
        !(s->plausibility_factor >= 1.0) || !isfinite(s->plausibility_factor) ||
        !(s->plausibility_margin >= 0.0) || !isfinite(s->plausibility_margin) ||
        !(s->sensor_range >= 0.0) || !isfinite(s->sensor_range) || s->max_implausible < 1 ||
        !(s->plausibility_reach >= 0.0) || !isfinite(s->plausibility_reach))
        return ICNDM_RTI_BAD_SETTINGS;
    for (int j = 0; j < NE; ++j)
        if (!(s->exogenous_max[j] >= 0.0) || !isfinite(s->exogenous_max[j]) ||
            !(s->exogenous_step[j] >= 0.0) || !isfinite(s->exogenous_step[j]))
            return ICNDM_RTI_BAD_SETTINGS;
    for (int k = 0; k < N; ++k)
        if (!(s->current_tightening[k] >= 0.0 && s->current_tightening[k] < 1.0))
            return ICNDM_RTI_BAD_SETTINGS;
    if (!initialised) rho0 = icr_solver.settings->rho;
    os = *icr_solver.settings;
    os.eps_abs = s->osqp_eps_abs;
    os.eps_rel = s->osqp_eps_rel;
    os.max_iter = s->osqp_max_iter;
    if (osqp_update_settings(&icr_solver, &os) != 0) return ICNDM_RTI_BAD_SETTINGS;
    S = *s;
    tighten = 0;
    for (int k = 0; k < N; ++k) {
        /* as the Python RTI: E_k (1 - t_k^2), subtracted from the scaled upper bound */
        cur_shift[k] = icr_Ec_cur[k] * S.current_tightening[k];
        if (S.current_tightening[k] != 0.0) tighten = 1;
    }
    initialised = 1;
    icndm_rti_reset();
    return ICNDM_RTI_OK;
}

static int usable(OSQPInt status) {
    /* solved, solved inaccurate, iteration limit: the iterate is used */
    return status == OSQP_SOLVED || status == OSQP_SOLVED_INACCURATE ||
           status == OSQP_MAX_ITER_REACHED;
}

/* Largest change of a scaled input (fraction of u_max) between z_new and z_old. */
static double input_step(const double *z_new, const double *z_old) {
    double m = 0.0;
    for (int i = 0; i < NUH; ++i) {
        double v = fabs((z_new[i] - z_old[i]) * icr_Dz[i]);
        if (v > m) m = v;
    }
    return m;
}

/* z_new <- z_old + a (z_new - z_old), entry by entry. */
static void damp(double *z_new, const double *z_old, int n, double a) {
    for (int i = 0; i < n; ++i) z_new[i] = z_old[i] + a * (z_new[i] - z_old[i]);
}

/* The linearisation point of the current QP (scaled z, y; predicted states / i_max). */
typedef struct {
    double z[ICR_NZ], y[ICR_NCON], x[NXH];
} icr_point;

/* One solve from x0 (an RTI step, or SQP iterations to sqp_tol): 1 and the plan on success.
 * Each QP is linearised at the last iterate; with sqp_step_limit > 0 the step from one
 * iterate to the next is scaled back so that no input moves by more than that fraction of
 * u_max (a step limit: the globalisation of the SQP). */
static int solve(const double *x0, const double *u_prev, const double *d, const double *w,
                 const double *ref, double rho, icndm_rti_info *info) {
    const double *arg[ICR_QP_SZ_ARG > 10 ? ICR_QP_SZ_ARG : 10];
    double *res[ICR_QP_SZ_RES > 10 ? ICR_QP_SZ_RES : 10];
    double mode = have_z ? 1.0 : 0.0, step = 0.0, last_step = 0.0, limit = S.sqp_step_limit;
    double zc[ICR_NZ], yc[ICR_NCON], xc[NXH];
    icr_point lin;
    OSQPInt status = 0;
    int iters = 0, qps = 0, converged = 0;
    double t0, t1;
    memcpy(zc, zs, sizeof zc);
    memcpy(yc, ys, sizeof yc);
    memcpy(xc, xtp, sizeof xc);
    arg[0] = x0; arg[1] = zc; arg[2] = yc; arg[3] = xc; arg[4] = w; arg[5] = d;
    arg[6] = ref; arg[7] = u_prev; arg[8] = &mode; arg[9] = &rho;
    res[0] = o_px; res[1] = o_ax; res[2] = o_l; res[3] = o_u; res[4] = o_q;
    res[5] = o_zws; res[6] = o_yws; res[7] = o_G; res[8] = o_g; res[9] = o_xl;
    for (int it = 0; it <= S.sqp_iterations; ++it) {
        t0 = now();
        if (icr_qp(arg, res, qp_iw, qp_w, 0) != 0) { status = 0; break; }
        if (tighten) /* the certified tube: the current rows' upper bounds, every QP */
            for (int k = 0; k < N; ++k) o_u[ICR_ROW_CUR + k] -= cur_shift[k];
        t1 = now();
        info->t_qp_data += t1 - t0;
        /* the point this QP is linearised at (the shifted warm start, then the iterate) */
        memcpy(lin.z, o_zws, sizeof lin.z);
        memcpy(lin.y, o_yws, sizeof lin.y);
#if ICNDM_RTI_CONDENSED
        memcpy(lin.x, o_xl, sizeof lin.x);
#endif
        /* later SQP iterations of the sparse form: q is unchanged, OSQP goes on from its
         * last iterate (as the Python RTI); the condensed q moves with the linearisation */
#if ICNDM_RTI_DAQP
        {
            int dq_iters = 0;
            int flag = dq_solve(zc, yc, &dq_iters);
            info->t_qp += now() - t1;
            /* DAQP's optimal (1) and soft optimal (2) are OSQP's solved; failures stay < 0 */
            status = flag > 0 ? OSQP_SOLVED : (OSQPInt)flag;
            iters += dq_iters;
            ++qps;
            if (flag < 0) break;
        }
#else
        osqp_update_data_vec(&icr_solver, (it == 0 || ICNDM_RTI_CONDENSED) ? o_q : OSQP_NULL,
                             o_l, o_u);
        osqp_update_data_mat(&icr_solver, ICNDM_RTI_CONDENSED ? o_px : OSQP_NULL, OSQP_NULL,
                             ICNDM_RTI_CONDENSED ? ICR_NNZ_P : 0, o_ax, OSQP_NULL, ICR_NNZ_A);
        if (it == 0) osqp_warm_start(&icr_solver, o_zws, o_yws);
        osqp_solve(&icr_solver);
        info->t_qp += now() - t1;
        status = icr_solver.info->status_val;
        iters += (int)icr_solver.info->iter;
        ++qps;
        memcpy(zc, icr_solver.solution->x, sizeof zc);
        memcpy(yc, icr_solver.solution->y, sizeof yc);
#endif
#if ICNDM_RTI_CONDENSED
        /* the predicted states of the solution, scaled: the next linearisation trajectory */
        for (int r = 0; r < NXH; ++r) {
            double acc = o_g[r];
            for (int c = 0; c < NUH; ++c) acc += o_G[r + c * NXH] * zc[c];
            xc[r] = acc;
        }
#endif
        mode = 2.0;
        if (!usable(status)) break;
        step = input_step(zc, lin.z);
        /* the step limit halves when a full step is not at most half the last one (the
         * Gauss-Newton iteration cycles there); converged is judged on the full step */
        if (it > 1 && step > ICR_CYCLE * last_step) limit = 0.5 * (limit < step ? limit : step);
        last_step = step;
        if (limit > 0.0 && it > 0 && step > limit) {
            /* the first QP's step from the shifted plan is the RTI's and stays whole */
            double a = limit / step;
            damp(zc, lin.z, ICR_NZ, a);
            damp(yc, lin.y, ICR_NCON, a);
#if ICNDM_RTI_CONDENSED
            damp(xc, lin.x, NXH, a);
#endif
        }
        if (S.sqp_tol > 0.0 && it > 0 && step <= S.sqp_tol) {
            converged = 1;
            break;
        }
    }
    info->qp_status = (int)status;
    info->iterations = iters;
    info->qps = qps;
    info->step = step;
    info->converged = converged;
    if (!usable(status) || !all_finite(zc, ICR_NZ)) {
        info->message = ICNDM_RTI_MSG_OSQP;
        return 0;
    }
    memcpy(zs, zc, sizeof zs);
    memcpy(ys, yc, sizeof ys);
    memcpy(xtp, xc, sizeof xtp);
    have_z = 1;
    for (int i = 0; i < NUH; ++i) plan[i] = (zc[i] * icr_Dz[i]) * ICNDM_RTI_U_MAX;
#if ICNDM_RTI_CONDENSED
    for (int i = 0; i < NXH; ++i) info->x_pred[i] = xc[i] * ICNDM_RTI_I_MAX;
#else
    for (int i = 0; i < NXH; ++i)
        info->x_pred[i] = (zc[NUH + i] * icr_Dz[NUH + i]) * ICNDM_RTI_I_MAX;
#endif
    info->message = status == OSQP_SOLVED ? ICNDM_RTI_MSG_OK : ICNDM_RTI_MSG_OSQP;
    return all_finite(plan, NUH);
}

int icndm_rti_solve_from(const double *x0, const double *u_prev, const double *w,
                         const double *ref, const double *d, double u_max, double *plan_out,
                         icndm_rti_info *info) {
    icndm_rti_info scratch;
    if (!initialised && icndm_rti_init(&icndm_rti_defaults) != 0) return ICNDM_RTI_BAD_SETTINGS;
    if (!info) info = &scratch;
    if (!all_finite(x0, NX) || !all_finite(u_prev, NU) || !all_finite(d, NX))
        return ICNDM_RTI_BAD_MEASUREMENT;
    if (!all_finite(ref, NX)) return ICNDM_RTI_BAD_REFERENCE;
    if (!all_finite(w, NE)) return ICNDM_RTI_BAD_EXOGENOUS;
    if (!(u_max > 0.0) || !isfinite(u_max)) return ICNDM_RTI_BAD_LIMIT;
    info->t_qp_data = info->t_qp = 0.0;
    if (!solve(x0, u_prev, d, w, ref, u_max / ICNDM_RTI_U_MAX, info)) {
        info->status = ICNDM_RTI_FALLBACK;
        return ICNDM_RTI_FALLBACK;
    }
    memcpy(plan_out, plan, sizeof plan);
    info->status = ICNDM_RTI_OK;
    return ICNDM_RTI_OK;
}

/* u scaled onto the circle of radius r if outside it (in place; MPCBase._in_circle). */
static void in_circle(double *u, double r) {
    double norm = sqrt(u[0] * u[0] + u[1] * u[1]);
    if (norm > r) {
        double f = r / norm;
        for (int i = 0; i < NU; ++i) u[i] *= f;
    }
}

/* The model's prediction of this measurement, F(y_prev, u_a, w_prev) without the disturbance
 * (MPCBase._prediction_of_measurement); 0 where there is none (first sample, or not needed).
 * applied (may be NULL): the voltage that acted on [t_{k-1}, t_k) as the plant reports it. */
static int predict_measurement(const double *applied, double *p) {
    if (!have_prev) return 0;
    if (applied) model_step(y_prev, applied, w_prev, p);
    else if (S.delay_compensation) memcpy(p, pred_next, sizeof(double) * NX);
    else if (S.disturbance_estimator || S.plausibility_check)
        model_step(y_prev, u_applied, w_prev, p);
    else return 0;
    return 1;
}

/* Whether y is implausible (PlausibilityCheck.verdict): 2 out of the sensor range, 1 farther
 * from pred (NULL: none) than R = factor reach (u_max + |u_a|) + margin (or a non-finite
 * distance), 0 plausible. */
static int implausible(const double *y, const double *pred, double u_max, const double *ua) {
    double yy = 0.0, ee = 0.0, r;
    int i;
    for (i = 0; i < NX; ++i) yy += y[i] * y[i];
    if (S.sensor_range > 0.0) {
        double rng = S.sensor_range * ICNDM_RTI_I_MAX;
        if (yy > rng * rng) return 2;
    }
    if (!pred) return 0;
    for (i = 0; i < NX; ++i) ee += (y[i] - pred[i]) * (y[i] - pred[i]);
    r = S.plausibility_factor * S.plausibility_reach *
            (u_max + sqrt(ua[0] * ua[0] + ua[1] * ua[1])) +
        S.plausibility_margin * ICNDM_RTI_I_MAX;
    return !(ee <= r * r); /* a NaN prediction reaches nothing */
}

/* The screen of the exogenous inputs (ExogenousScreen.screen): the w to use into wv; 1 if w
 * was implausible: above exogenous_max (replaced), or moved by more than exogenous_step per
 * sample since the last plausible w (replaced; accepted on the max_implausible-th in a row). */
static int screen_exogenous(const double *w, double *wv) {
    int out = 0, bad_step = 0, j;
    for (j = 0; j < NE; ++j)
        if (S.exogenous_max[j] > 0.0 && fabs(w[j]) > S.exogenous_max[j]) out = 1;
    if (!out && w_have)
        for (j = 0; j < NE; ++j)
            if (S.exogenous_step[j] > 0.0 && fabs(w[j] - w_good[j]) > S.exogenous_step[j] * w_gap)
                bad_step = 1;
    memcpy(wv, w, sizeof(double) * NE);
    if (!out && !bad_step) {
        memcpy(w_good, w, sizeof w_good);
        w_have = w_gap = 1;
        w_run = 0;
        return 0;
    }
    ++w_run;
    ++w_total;
    if (bad_step && w_run >= S.max_implausible) { /* the rate bound was wrong: re-anchor */
        memcpy(w_good, w, sizeof w_good);
        w_have = w_gap = 1;
        w_run = 0;
        return 1;
    }
    ++w_gap;
    if (w_have) memcpy(wv, w_good, sizeof(double) * NE);
    else memset(wv, 0, sizeof(double) * NE); /* first sample: nothing plausible yet */
    return 1;
}

int icndm_rti_step_ctx(const double *y, const double *ref, const double *w, double u_max,
                       const double *applied, double *u, icndm_rti_info *info) {
    icndm_rti_info scratch;
    double pred_now[NX], x0[NX], un[NU], ua[NU], yv[NX], p[NX], pd[NX], wv[NE];
    int ok, i, have_p, flagged = 0, w_flag = 0, reanchored = 0;
    if (!all_finite(y, NX)) return ICNDM_RTI_BAD_MEASUREMENT;
    if (!all_finite(ref, NX)) return ICNDM_RTI_BAD_REFERENCE;
    if (!all_finite(w, NE)) return ICNDM_RTI_BAD_EXOGENOUS;
    if (!(u_max > 0.0) || !isfinite(u_max)) return ICNDM_RTI_BAD_LIMIT;
    if (applied && !all_finite(applied, NU)) return ICNDM_RTI_BAD_APPLIED;
    if (!initialised && icndm_rti_init(&icndm_rti_defaults) != 0) return ICNDM_RTI_BAD_SETTINGS;
    if (!info) info = &scratch;
    /* a limit equal to the nominal one up to rounding is the nominal one */
    if (fabs(u_max - ICNDM_RTI_U_MAX) <= 1e-12 * ICNDM_RTI_U_MAX) u_max = ICNDM_RTI_U_MAX;
    memcpy(yv, y, sizeof yv);
    memcpy(wv, w, sizeof wv);
    if (S.plausibility_check) w_flag = screen_exogenous(w, wv);
    w = wv; /* from here on the screened input */
    info->exogenous_implausible = w_flag;
    info->exogenous_implausible_total = w_total;
    info->reanchored = 0;
    have_p = predict_measurement(applied, p);
    info->have_prediction = 0;
    if (S.plausibility_check) {
        /* the screen: the prediction with this sample's disturbance estimate */
        if (have_p)
            for (i = 0; i < NX; ++i) pd[i] = p[i] + dist[i];
        memcpy(ua, applied ? applied : u_applied, sizeof ua);
        flagged = implausible(y, have_p ? pd : (const double *)0, u_max, ua);
        if (have_p) memcpy(info->predicted, pd, sizeof pd);
        info->have_prediction = have_p;
        if (!flagged) {
            implausible_run = 0;
        } else {
            ++implausible_run;
            ++implausible_total;
            if (implausible_run >= S.max_implausible && flagged == 1) {
                /* the prediction failed, not the sensor: accept y, restart the estimate */
                implausible_run = 0;
                ++reanchor_total;
                reanchored = 1;
                memset(dist, 0, sizeof dist);
            } else if (implausible_run >= S.max_implausible) {
                info->implausible = 1;
                info->implausible_run = implausible_run;
                info->implausible_total = implausible_total;
                info->status = ICNDM_RTI_IMPLAUSIBLE;
                return ICNDM_RTI_IMPLAUSIBLE;
            } else if (have_p) {
                memcpy(yv, pd, sizeof yv);
            } else {
                memset(yv, 0, sizeof yv); /* first sample: nothing to predict from */
            }
        }
    }
    info->implausible = flagged != 0;
    info->reanchored = reanchored;
    info->reanchor_total = reanchor_total;
    info->implausible_run = implausible_run;
    info->implausible_total = implausible_total;
    if (S.disturbance_estimator && have_p && !flagged)
        for (i = 0; i < NX; ++i) dist[i] += S.disturbance_gain * (yv[i] - p[i] - dist[i]);
    memcpy(ua, u_last, sizeof ua); /* what the plant applies on [t_k, t_{k+1}) */
    if (S.delay_compensation) {
        /* the command computed now acts from t_{k+1}: start the horizon at the prediction of
         * x_{k+1} with the command the plant applies on [t_k, t_{k+1}), within this sample's
         * circle */
        if (u_max < u_issued_radius) in_circle(ua, u_max);
        model_step(yv, ua, w, pred_now);
        for (i = 0; i < NX; ++i) x0[i] = pred_now[i] + dist[i];
    } else {
        for (i = 0; i < NX; ++i) x0[i] = yv[i];
    }
    memcpy(info->disturbance, dist, sizeof dist);
    memcpy(info->x0, x0, sizeof x0);
    info->qp_status = info->iterations = info->qps = info->converged = 0;
    info->step = 0.0;
    info->t_qp_data = info->t_qp = 0.0;
    if (inject > 0) {
        --inject;
        info->message = ICNDM_RTI_MSG_INJECTED;
        ok = 0;
    } else {
        ok = solve(x0, u_last, dist, w, ref, u_max / ICNDM_RTI_U_MAX, info);
    }
    if (!ok) {
        info->failures = ++failures;
        if (failures >= S.max_failures) {
            info->status = ICNDM_RTI_SOLVER_ERROR;
            return ICNDM_RTI_SOLVER_ERROR;
        }
        if (have_plan && plan_pos + 1 < N) {
            ++plan_pos;
            memcpy(un, plan_used + plan_pos * NU, sizeof un);
        } else {
            memcpy(un, u_last, sizeof un); /* plan used up: zero voltage change */
        }
        info->status = ICNDM_RTI_FALLBACK;
    } else {
        failures = 0;
        info->failures = 0;
        memcpy(plan_used, plan, sizeof plan);
        have_plan = 1;
        plan_pos = 0;
        memcpy(un, plan, sizeof un);
        info->status = ICNDM_RTI_OK;
    }
    /* never command outside the circle (the QP meets the polygon only to its tolerance) */
    in_circle(un, u_max);
    if (S.delay_compensation) {
        memcpy(pred_next, pred_now, sizeof pred_next);
        memcpy(u_applied, ua, sizeof u_applied);
    } else {
        memcpy(u_applied, un, sizeof u_applied);
    }
    memcpy(u_last, un, sizeof u_last);
    u_issued_radius = u_max;
    memcpy(y_prev, yv, sizeof y_prev);
    memcpy(w_prev, w, sizeof w_prev);
    have_prev = 1;
    memcpy(u, un, sizeof un);
    return info->status;
}

int icndm_rti_step(const double *y, const double *ref, const double *w, double *u,
                   icndm_rti_info *info) {
    return icndm_rti_step_ctx(y, ref, w, ICNDM_RTI_U_MAX, (const double *)0, u, info);
}
