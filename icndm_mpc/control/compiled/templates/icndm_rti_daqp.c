/*
 * icndm_rti_daqp.c -- the DAQP adapter of the compiled RTI (template of
 * icndm_mpc.control.compiled; read icndm_rti.h).
 *
 * DAQP (Arnstrom, Bemporad, Axehill; MIT licence, LICENSE beside its sources in daqp/) is
 * compiled from the sources of its release ICR_DAQP_VERSION: only its active-set core
 * (daqp.c, auxiliary.c, factorization.c), none of its setup code, which allocates. Its
 * workspace is wired here to arrays of the caller's icndm_rti_workspace, once, in
 * icr_daqp_init, with the sizes DAQP's allocate_daqp_workspace/allocate_daqp_ldp give it.
 * The writes into DAQP's workspace fields below are tied to that release's layout: the
 * static assertions stop the build on any other.
 *
 * The QP z'Hz / 2 + q'z, l <= A z <= u goes to DAQP in t = R z (H = R'R, R upper, in DAQP's
 * variable order): t't / 2 + (R^-T q)'t, l <= (A R^-1) t <= u, DAQP's "LDP" with an identity
 * Hessian; the active-set iterations are DAQP's own. A bound row on a variable that H does not
 * couple stays a bound on one t (t_j = R_jj z_j): a simple bound, at no cost in DAQP's updates.
 * The transformation (Cholesky factor, M = A R^-1, DAQP's row normalisation and shifted
 * bounds) is done here column by column, so that the compiler vectorises over the rows:
 * DAQP's own loops are latency-bound dot products (4x slower measured on this QP).
 */
#include <math.h>
#include <stddef.h>
#include <string.h>

#include "icndm_rti_internal.h"
#include "daqp.h"       /* daqp_ldp, ldp2qp_solution, reset_daqp_workspace */
#include "auxiliary.h"  /* daqp_activate_constraints, daqp_refine_primal */

/* The release and the layout this adapter was written for. */
#define ICR_STR_(x) #x
#define ICR_STR(x) ICR_STR_(x)
_Static_assert(ICR_DAQP_MAJOR == 0 && ICR_DAQP_MINOR == 11,
               "icndm_rti_daqp.c: written for DAQP 0.11 (daqp_version.h)");
_Static_assert(sizeof(c_float) == sizeof(icndm_rti_real),
               "DAQP built in the library's precision (-DDAQP_SINGLE_PRECISION: single)");
_Static_assert(offsetof(DAQPProblem, problem_type) == offsetof(DAQPProblem, nh) + sizeof(int),
               "DAQPProblem of DAQP 0.11");
_Static_assert(offsetof(DAQPSettings, presolve) == offsetof(DAQPSettings, eq_reduction) +
                                                       sizeof(int),
               "DAQPSettings of DAQP 0.11");
_Static_assert(offsetof(DAQPWorkspace, M) == offsetof(DAQPWorkspace, ms) + sizeof(int) ||
                   offsetof(DAQPWorkspace, M) == offsetof(DAQPWorkspace, ms) + 2 * sizeof(int),
               "DAQPWorkspace of DAQP 0.11: n, m, ms, then M");
_Static_assert(offsetof(DAQPWorkspace, state) > offsetof(DAQPWorkspace, w_us),
               "DAQPWorkspace of DAQP 0.11: the soft weights, then state, last");
_Static_assert(DAQP_ACTIVE == 1 && DAQP_IMMUTABLE == 4 && DAQP_EXIT_OPTIMAL == 1 &&
                   DAQP_EXIT_INFEASIBLE == -1 && DAQP_EXIT_NONCONVEX == -5,
               "DAQP 0.11's sense bits and exit flags");

#define NZ ICR_NZ
#define NC ICR_NCON

/* The QP's CSC patterns and its layout for DAQP (icndm_rti_data.c; icndm_mpc.control.compiled.build
 * .daqp_layout): DAQP's variable j is the QP's perm[j] (iperm the inverse); QP row r is DAQP's
 * simple bound of variable row[r] if row[r] < ms, else its general row row[r]. */
extern const int icr_P_colptr[ICR_NZ + 1], icr_P_rowind[ICR_POS(ICR_NNZ_P)];
extern const int icr_A_colptr[ICR_NZ + 1], icr_A_rowind[ICR_NNZ_A];
extern const int icr_dq_ms, icr_dq_perm[ICR_NZ], icr_dq_iperm[ICR_NZ], icr_dq_row[ICR_NCON];
/* icr_dq_reach[j]: the general rows (sorted by their first column) that column j of A R^-1
 * can touch are the first icr_dq_reach[j]; the others are zero there */
extern const int icr_dq_reach[ICR_NZ];

void icr_daqp_init(icr_state *st) {
    icr_daqp *q = &st->dq;
    DAQPWorkspace *w = &q->work;
    DAQPSettings *s = &q->settings;
    memset(q, 0, sizeof *q); /* every array zero: the structural zeros of M stay zero */
    /* DAQP's default settings (its constants.h) */
    s->primal_tol = DAQP_DEFAULT_PRIM_TOL;
    s->dual_tol = DAQP_DEFAULT_DUAL_TOL;
    s->zero_tol = DAQP_DEFAULT_ZERO_TOL;
    s->pivot_tol = DAQP_DEFAULT_PIVOT_TOL;
    s->progress_tol = DAQP_DEFAULT_PROG_TOL;
    s->cycle_tol = DAQP_DEFAULT_CYCLE_TOL;
    s->iter_limit = DAQP_DEFAULT_ITER_LIMIT;
    s->fval_bound = DAQP_INF;
    s->eps_prox = DAQP_DEFAULT_EPS_PROX;
    s->eta_prox = DAQP_DEFAULT_ETA;
    s->rho_soft = DAQP_DEFAULT_RHO_SOFT;
    s->w_soft = DAQP_DEFAULT_W_SOFT;
    s->rel_subopt = DAQP_DEFAULT_REL_SUBOPT;
    s->abs_subopt = DAQP_DEFAULT_ABS_SUBOPT;
    s->sing_tol = DAQP_DEFAULT_SING_TOL;
    s->refactor_tol = DAQP_DEFAULT_REFACTOR_TOL;
    s->time_limit = 0;
    s->eq_reduction = DAQP_EQ_REDUCTION_OFF;
    s->presolve = 0;
    /* the problem DAQP refines its primal solution on (daqp_refine_primal): the LDP's rows
     * unnormalised, its bounds; t't/2 + v't (H, f unused there) */
    q->qp.n = NZ;
    q->qp.m = NC;
    q->qp.ms = icr_dq_ms;
    q->qp.A = q->Mraw;
    q->qp.bupper = q->bu;
    q->qp.blower = q->bl;
    q->qp.sense = q->sense;
    q->qp.nh = 0;
    /* the workspace: the pointers DAQP's setup would allocate, none of the optional parts
     * (branch and bound, hierarchy, AVI, equality elimination, soft weights, Mu batching) */
    w->qp = &q->qp;
    w->n = NZ;
    w->m = NC;
    w->ms = icr_dq_ms;
    w->M = q->M;
    w->dupper = q->dupper;
    w->dlower = q->dlower;
    w->v = q->v;
    w->sense = q->sense;
    w->scaling = q->scaling;
    for (int i = 0; i < icr_dq_ms; ++i) q->scaling[i] = 1.0;
    w->u = q->u;
    w->x = q->u; /* as DAQP's allocation: x shares u */
    w->xold = q->xold;
    w->lam = q->lam_w;
    w->lam_star = q->lam_star;
    w->L = q->L;
    w->D = q->D;
    w->xldl = q->xldl;
    w->zldl = q->zldl;
    w->WS = q->WS;
    w->prox_mask = q->prox_mask;
    w->settings = s;
    w->outer_iter = 1;
    reset_daqp_workspace(w);
    q->cold = 1;
}

/* R (column-major upper, H = R'R) of icr_qp's upper triangle of H, in DAQP's order: 0 if H
 * is not positive definite, a pivot at or below DAQP's zero_tol included (DAQP's own
 * factorisation tests the same). Right-looking: the trailing update runs down contiguous
 * columns. */
static int dq_factor(icr_state *st) {
    icr_daqp *q = &st->dq;
    const c_float tol = q->settings.zero_tol;
    /* zeros first: the last factor's fill-in must not survive where P has no entry */
    memset(q->W, 0, sizeof q->W);
    for (int c = 0; c < NZ; ++c)
        for (int k = icr_P_colptr[c]; k < icr_P_colptr[c + 1]; ++k) {
            int i = icr_dq_iperm[icr_P_rowind[k]], j = icr_dq_iperm[c];
            q->W[i < j ? j * NZ + i : i * NZ + j] = st->o_px[k]; /* upper, column-major */
        }
    for (int k = 0; k < NZ; ++k) {
        c_float d = q->W[k * NZ + k], inv;
        if (!(d > tol)) return 0;
        d = ICR_SQRT(d);
        inv = 1.0 / d;
        q->R[k * NZ + k] = d;
        for (int j = k + 1; j < NZ; ++j) q->R[j * NZ + k] = q->rk[j] = q->W[j * NZ + k] * inv;
        for (int j = k + 1; j < NZ; ++j) {
            c_float *wj = q->W + j * NZ, rkj = q->rk[j];
            if (rkj == 0.0) continue; /* nothing to update (e.g. below an uncoupled slack) */
            for (int i = k + 1; i <= j; ++i) wj[i] -= q->rk[i] * rkj;
        }
    }
    return 1;
}

/* This QP as DAQP's LDP, into DAQP's workspace; DAQP_EXIT_INFEASIBLE if a row's bounds cross
 * (as DAQP's own update checks), else 0. */
static int dq_load(icr_state *st) {
    icr_daqp *q = &st->dq;
    DAQPWorkspace *wk = &q->work;
    const int ms = icr_dq_ms, ng = NC - icr_dq_ms;
    const c_float zero_tol = wk->settings->zero_tol;
    c_float *v = q->v;
    /* A's general rows column-major into Mc, where M = A R^-1 then forms in place (column j
     * of A only has rows it can touch, the first icr_dq_reach[j]), the bound rows'
     * coefficients */
    for (int c = 0; c < NZ; ++c) {
        int j = icr_dq_iperm[c];
        memset(q->Mc + j * NC, 0, sizeof(c_float) * icr_dq_reach[j]);
        for (int k = icr_A_colptr[c]; k < icr_A_colptr[c + 1]; ++k) {
            int d = icr_dq_row[icr_A_rowind[k]];
            if (d < ms) q->coef[d] = st->o_ax[k];
            else q->Mc[j * NC + (d - ms)] = st->o_ax[k];
        }
        q->q[j] = st->o_q[c];
    }
    /* M = A R^-1, column j: (A_j - sum_{i<j} M_i R_ij) / R_jj, over the rows it can touch
     * (the rest of Mc is never written: zero) */
    for (int j = 0; j < NZ; ++j) {
        c_float *mj = q->Mc + j * NC, inv = 1.0 / q->R[j * NZ + j];
        const int nj = icr_dq_reach[j];
        for (int i = 0; i < j; ++i) {
            const c_float *mi = q->Mc + i * NC;
            c_float rij = q->R[j * NZ + i];
            const int ni = icr_dq_reach[i];
            if (rij != 0.0)
                for (int r = 0; r < ni; ++r) mj[r] -= mi[r] * rij;
        }
        for (int r = 0; r < nj; ++r) mj[r] *= inv;
    }
    /* v = R^-T q (forward) */
    for (int j = 0; j < NZ; ++j) {
        const c_float *rj = q->R + j * NZ;
        c_float s = q->q[j];
        for (int i = 0; i < j; ++i) s -= rj[i] * v[i];
        v[j] = s / rj[j];
    }
    /* bounds in DAQP's order; a bound row a z_j in [l, u] is t_j = f a z_j, f = R_jj / a:
     * t_j in [f l, f u], the ends swapped when f < 0 (a < 0); infinities stay infinite */
    for (int r = 0; r < NC; ++r) {
        int d = icr_dq_row[r];
        if (d < ms) {
            c_float f = q->R[d * NZ + d] / q->coef[d];
            c_float lf = st->o_l[r] <= -1e30 ? (f > 0.0 ? -1e30 : 1e30) : st->o_l[r] * f;
            c_float uf = st->o_u[r] >= 1e30 ? (f > 0.0 ? 1e30 : -1e30) : st->o_u[r] * f;
            q->bl[d] = f > 0.0 ? lf : uf;
            q->bu[d] = f > 0.0 ? uf : lf;
        } else {
            q->bl[d] = st->o_l[r];
            q->bu[d] = st->o_u[r];
        }
    }
    /* DAQP's update_d for the simple bounds (Rinv = I: d = b + v) */
    for (int j = 0; j < ms; ++j) {
        q->dupper[j] = q->bu[j] + v[j];
        q->dlower[j] = q->bl[j] + v[j];
    }
    /* its normalize_M and update_d for the general rows: unit norm, d = (b + M v) scaling */
    memset(q->s, 0, sizeof q->s);
    memset(q->Mv, 0, sizeof q->Mv);
    for (int j = 0; j < NZ; ++j) {
        const c_float *mj = q->Mc + j * NC;
        const int nj = icr_dq_reach[j];
        c_float vj = v[j];
        for (int r = 0; r < nj; ++r) {
            q->s[r] += mj[r] * mj[r];
            q->Mv[r] += mj[r] * vj;
        }
    }
    for (int r = 0; r < ng; ++r) {
        int d = ms + r;
        c_float sc;
        if (q->s[r] < zero_tol) { /* a zero row: ignored, as DAQP does */
            q->sense[d] = DAQP_IMMUTABLE;
            sc = 1.0;
        } else {
            sc = 1.0 / ICR_SQRT(q->s[r]);
        }
        q->scaling[d] = sc;
        q->sc[r] = sc;
        q->dupper[d] = (q->bu[d] + q->Mv[r]) * sc;
        q->dlower[d] = (q->bl[d] + q->Mv[r]) * sc;
    }
    /* DAQP's M (row-major), normalised, and unnormalised for its refinement: the entries left
     * of a row's first column stay zero */
    for (int j = 0; j < NZ; ++j) {
        const c_float *mj = q->Mc + j * NC;
        const int nj = icr_dq_reach[j];
        for (int r = 0; r < nj; ++r) {
            q->Mraw[r * NZ + j] = mj[r];
            q->M[r * NZ + j] = mj[r] * q->sc[r];
        }
    }
    /* as DAQP's update: crossed bounds are infeasible, equal ones an equality (kept active);
     * a row immutable last time (zero or equal) that is neither now is a free row again */
    for (int i = 0; i < NC; ++i) {
        c_float diff = q->bu[i] - q->bl[i];
        if (i >= ms && q->s[i - ms] < zero_tol) continue;
        if (q->sense[i] & DAQP_IMMUTABLE) q->sense[i] = 0;
        if (diff < -wk->settings->primal_tol) return DAQP_EXIT_INFEASIBLE;
        if (diff < zero_tol) q->sense[i] |= DAQP_ACTIVE + DAQP_IMMUTABLE;
    }
    return 0;
}

/* No inequality in the working set (immutable rows, zero or equality, keep their sense). */
static void dq_clear_working_set(icr_daqp *q) {
    for (int i = 0; i < NC; ++i)
        if (!(q->sense[i] & DAQP_IMMUTABLE)) q->sense[i] = 0;
}

/* DAQP's daqp_solve for this workspace (no branch and bound, hierarchy, AVI, proximal
 * iterations or equality elimination): the LDP's active-set iterations, x = t, the refinement
 * of x; DAQP's exit flag. (daqp_solve's noise-floor recheck of a solution only turns an
 * optimum into an inexact one, still > 0: solved here either way.) */
static int dq_ldp(DAQPWorkspace *w) {
    int flag;
    w->outer_iter = 1;
    flag = daqp_ldp(w);
    if (flag > 0) {
        ldp2qp_solution(w);
        daqp_refine_primal(w);
    }
    return flag;
}

int icr_daqp_solve(icr_state *st, c_float *z, c_float *y, int *iters) {
    icr_daqp *q = &st->dq;
    DAQPWorkspace *w = &q->work;
    int flag;
    *iters = 0;
    if (!dq_factor(st)) return DAQP_EXIT_NONCONVEX;
    flag = dq_load(st);
    if (flag < 0) {
        q->cold = 1;
        return flag;
    }
    if (q->cold) dq_clear_working_set(q);
    reset_daqp_workspace(w);
    if (daqp_activate_constraints(w) < 0) {
        /* the old working set is degenerate for this QP: start from none but the equalities
         * (they must be in it); if they alone are degenerate, fail */
        dq_clear_working_set(q);
        reset_daqp_workspace(w);
        flag = daqp_activate_constraints(w);
        if (flag < 0) {
            q->cold = 1;
            return flag;
        }
    }
    q->cold = 0;
    /* DAQP's loop runs iter_limit - 1 iterations: at most daqp_max_iter (the budget) */
    q->settings.iter_limit = st->S.daqp_max_iter + 1;
    flag = dq_ldp(w);
    *iters = w->iterations;
    if (flag < 0) {
        q->cold = 1;
        return flag;
    }
    /* t: DAQP's x; z = R^-1 t (backward, column by column), back into the QP's order */
    for (int j = NZ - 1; j >= 0; --j) {
        const c_float *rj = q->R + j * NZ;
        w->x[j] /= rj[j];
        for (int i = 0; i < j; ++i) w->x[i] -= rj[i] * w->x[j];
    }
    for (int j = 0; j < NZ; ++j) z[icr_dq_perm[j]] = w->x[j];
    /* the multipliers of DAQP's rows before their normalisation (ldp2qp_solution scaled
     * lam_star back), zero off the working set and, as DAQP reports them, where a mutable
     * hard row's has the wrong sign (within dual_tol); then the QP's rows (OSQP's sign: > 0
     * at an upper bound); a bound row a z_j is t_j = R_jj z_j */
    memset(q->lam, 0, sizeof q->lam);
    for (int i = 0; i < w->n_active; ++i) {
        const int id = w->WS[i], sn = q->sense[id];
        const c_float lam = w->lam_star[i];
        int wrong = (sn & DAQP_LOWER) ? lam > 0.0 : lam < 0.0;
        q->lam[id] = (!(sn & (DAQP_IMMUTABLE | DAQP_SOFT)) && wrong) ? 0.0 : lam;
    }
    for (int i = 0; i < NC; ++i) {
        int d = icr_dq_row[i];
        y[i] = d < icr_dq_ms ? q->lam[d] * q->R[d * NZ + d] / q->coef[d] : q->lam[d];
    }
    return flag;
}
