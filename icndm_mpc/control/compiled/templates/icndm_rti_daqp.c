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
 * The transformation follows DAQP's own (utils.c: daqp_update_Rinv, daqp_update_M,
 * daqp_normalize_M, daqp_update_d: R^-1 explicitly, M = A R^-1, rows of unit norm, shifted
 * bounds), written for this QP's structure, which is known when the code is generated: H is
 * diag(h_s) on the ms simple-bound variables and a dense block H_u on the nu others, so R^-1
 * is diag(1 / sqrt(h_s)) and the inverse of H_u's factor, factored and inverted in place
 * (row-major: every inner loop runs along a contiguous row); a row of A has a few entries
 * (icr_dq_gptr/gcol/gax: A's general rows as CSR), so its row of M is the sum of that many
 * rows of R^-1, formed in DAQP's row-major M directly; a two-entry row (a polygon row, on
 * one stage's two inputs) in one pass, its norm first from the Gram matrix of its two rows
 * of R^-1; M v = A (H^-1 q) from A's entries. No dense product, no copy of M. (Measured with
 * callgrind on the harness, shipped ICNDM, N = 10, double: icr_daqp_solve's own instructions
 * per step from 133,000 to 63,000 against the column-by-column dense transformation this
 * replaced; the workspace from 136,640 to 63,040 bytes.)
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
                   DAQP_EXIT_INFEASIBLE == -1 && DAQP_EXIT_NONCONVEX == -5 &&
                   DAQP_EXIT_ITERLIMIT == ICR_DQ_BUDGET_SPENT,
               "DAQP 0.11's sense bits and exit flags");

/* Every field of DAQP's structs that this adapter writes, and those it leaves 0 (NULL: a part
 * not used) by its memset, with the type it gives them. DAQP's public set-up (setup_daqp,
 * allocate_daqp_workspace, daqp_default_settings in api.c) allocates from the heap, which this
 * library may not: the adapter fills the structs itself, so that a release which renames,
 * retypes or drops one of them stops the build here rather than the solve at run time
 * (tests/test_daqp_fields.py checks that each field written below has its line). */
#define ICR_DAQP_FIELD(T, f, type) \
    _Static_assert(_Generic(((T *)0)->f, type: 1, default: 0), #T "." #f ": " #type \
                   " in DAQP 0.11")
ICR_DAQP_FIELD(DAQPSettings, primal_tol, c_float);
ICR_DAQP_FIELD(DAQPSettings, dual_tol, c_float);
ICR_DAQP_FIELD(DAQPSettings, zero_tol, c_float);
ICR_DAQP_FIELD(DAQPSettings, pivot_tol, c_float);
ICR_DAQP_FIELD(DAQPSettings, progress_tol, c_float);
ICR_DAQP_FIELD(DAQPSettings, cycle_tol, int);
ICR_DAQP_FIELD(DAQPSettings, iter_limit, int);
ICR_DAQP_FIELD(DAQPSettings, fval_bound, c_float);
ICR_DAQP_FIELD(DAQPSettings, eps_prox, c_float);
ICR_DAQP_FIELD(DAQPSettings, eta_prox, c_float);
ICR_DAQP_FIELD(DAQPSettings, rho_soft, c_float);
ICR_DAQP_FIELD(DAQPSettings, w_soft, c_float);
ICR_DAQP_FIELD(DAQPSettings, rel_subopt, c_float);
ICR_DAQP_FIELD(DAQPSettings, abs_subopt, c_float);
ICR_DAQP_FIELD(DAQPSettings, sing_tol, c_float);
ICR_DAQP_FIELD(DAQPSettings, refactor_tol, c_float);
ICR_DAQP_FIELD(DAQPSettings, time_limit, c_float);
ICR_DAQP_FIELD(DAQPSettings, eq_reduction, int);
ICR_DAQP_FIELD(DAQPSettings, presolve, int);
ICR_DAQP_FIELD(DAQPProblem, n, int);
ICR_DAQP_FIELD(DAQPProblem, m, int);
ICR_DAQP_FIELD(DAQPProblem, ms, int);
ICR_DAQP_FIELD(DAQPProblem, A, c_float *);
ICR_DAQP_FIELD(DAQPProblem, bupper, c_float *);
ICR_DAQP_FIELD(DAQPProblem, blower, c_float *);
ICR_DAQP_FIELD(DAQPProblem, sense, int *);
ICR_DAQP_FIELD(DAQPProblem, nh, int);
ICR_DAQP_FIELD(DAQPProblem, H, c_float *);        /* 0: unused by daqp_refine_primal */
ICR_DAQP_FIELD(DAQPProblem, f, c_float *);        /* 0 */
ICR_DAQP_FIELD(DAQPProblem, break_points, int *); /* 0: no hierarchy */
ICR_DAQP_FIELD(DAQPProblem, problem_type, int);   /* 0: a QP */
ICR_DAQP_FIELD(DAQPWorkspace, qp, DAQPProblem *);
ICR_DAQP_FIELD(DAQPWorkspace, n, int);
ICR_DAQP_FIELD(DAQPWorkspace, m, int);
ICR_DAQP_FIELD(DAQPWorkspace, ms, int);
ICR_DAQP_FIELD(DAQPWorkspace, M, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, dupper, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, dlower, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, v, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, sense, int *);
ICR_DAQP_FIELD(DAQPWorkspace, scaling, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, u, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, x, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, xold, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, lam, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, lam_star, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, L, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, D, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, xldl, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, zldl, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, WS, int *);
ICR_DAQP_FIELD(DAQPWorkspace, prox_mask, int *);
ICR_DAQP_FIELD(DAQPWorkspace, settings, DAQPSettings *);
ICR_DAQP_FIELD(DAQPWorkspace, outer_iter, int);
ICR_DAQP_FIELD(DAQPWorkspace, Rinv, c_float *);           /* 0: R^-1 applied here (dq_rinv) */
ICR_DAQP_FIELD(DAQPWorkspace, RinvD, c_float *);          /* 0 */
ICR_DAQP_FIELD(DAQPWorkspace, bnb, DAQPBnB *);            /* 0: no branch and bound */
ICR_DAQP_FIELD(DAQPWorkspace, hierarchy, DAQPHierarchy *); /* 0: not hierarchical */
ICR_DAQP_FIELD(DAQPWorkspace, avi, DAQPAVI *);            /* 0: a QP */
ICR_DAQP_FIELD(DAQPWorkspace, eq, DAQPEqElim *);          /* 0: no equality elimination */
ICR_DAQP_FIELD(DAQPWorkspace, timer, void *);             /* 0: no time limit */
ICR_DAQP_FIELD(DAQPWorkspace, Mu, c_float *);             /* 0: no batched feasibility scan */
ICR_DAQP_FIELD(DAQPWorkspace, rho_ls, c_float *);         /* 0: uniform soft weights */
ICR_DAQP_FIELD(DAQPWorkspace, rho_us, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, w_ls, c_float *);
ICR_DAQP_FIELD(DAQPWorkspace, w_us, c_float *);

#define NZ ICR_NZ
#define NC ICR_NCON

/* The QP's layout for DAQP (icndm_rti_data.c; icndm_mpc.control.compiled.daqp_layout
 * .patterns): DAQP's variable j is the QP's perm[j]; QP row r is DAQP's simple bound of
 * variable row[r] if row[r] < ms, else its general row row[r] (qrow the inverse); P's entry k goes to H_u[pdst[k]]
 * (row-major upper) or, if pdst[k] < 0, to h_s[-1 - pdst[k]]; DAQP's general row g has the
 * entries gptr[g] .. gptr[g + 1] - 1: DAQP's columns gcol (ascending), A's entries gax; the
 * coefficient of simple bound j is A's entry bax[j]; gpair[g] >= 0: row g has two entries, on
 * coupled columns, and rows of the same gpair combine the same two columns. */
extern const int icr_dq_perm[ICR_NZ], icr_dq_row[ICR_NCON], icr_dq_qrow[ICR_NCON],
    icr_dq_pdst[];
extern const int icr_dq_gptr[ICR_DQ_NG + 1], icr_dq_gcol[], icr_dq_gax[], icr_dq_bax[];
extern const int icr_dq_gpair[ICR_DQ_NG];

/* The inner loops run along a row of R, R^-1 or M, a few to nu entries: unrolled 4 times
 * (GCC, Clang), the loop's overhead is a quarter per entry on a scalar FPU. */
#if defined(__GNUC__) && !defined(__clang__)
#define ICR_UNROLL _Pragma("GCC unroll 4")
#elif defined(__clang__)
#define ICR_UNROLL _Pragma("clang loop unroll_count(4)")
#else
#define ICR_UNROLL
#endif

#define MS ICR_DQ_MS
#define NU_D ICR_DQ_NU
#define NG ICR_DQ_NG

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
    /* the problem DAQP refines its primal solution on (daqp_refine_primal): the LDP itself,
     * its normalised rows and shifted bounds d (dq_ldp refines u before x = u - v and before
     * the multipliers are scaled back); u'u/2 (H, f unused there) */
    q->qp.n = NZ;
    q->qp.m = NC;
    q->qp.ms = MS;
    q->qp.A = q->M;
    q->qp.bupper = q->dupper;
    q->qp.blower = q->dlower;
    q->qp.sense = q->sense;
    q->qp.nh = 0;
    /* the workspace: the pointers DAQP's setup would allocate, none of the optional parts
     * (branch and bound, hierarchy, AVI, equality elimination, soft weights, Mu batching) */
    w->qp = &q->qp;
    w->n = NZ;
    w->m = NC;
    w->ms = MS;
    w->M = q->M;
    w->dupper = q->dupper;
    w->dlower = q->dlower;
    w->v = q->v;
    w->sense = q->sense;
    w->scaling = q->scaling;
    for (int i = 0; i < MS; ++i) q->scaling[i] = 1.0;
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

/* R^-1 (H = R'R) of icr_qp's upper triangle of H, in DAQP's order: rs (the simple-bound
 * variables' R) and U (R^-1 of the coupled block); 0 if H is not positive definite, a pivot
 * at or below DAQP's zero_tol included (DAQP's own factorisation tests the same). */
static int dq_factor(icr_state *st) {
    icr_daqp *q = &st->dq;
    const c_float tol = q->settings.zero_tol;
    c_float *U = q->U, *tmp = q->q; /* (q is loaded after this: scratch here) */
    /* zeros first: the last factor's fill-in must not survive where P has no entry */
    memset(U, 0, sizeof q->U);
    for (int k = 0; k < ICR_NNZ_P; ++k) {
        int d = icr_dq_pdst[k];
        if (d < 0) q->rs[-1 - d] = st->o_px[k];
        else U[d] = st->o_px[k];
    }
    for (int j = 0; j < MS; ++j) {
        if (!(q->rs[j] > tol)) return 0;
        q->rs[j] = ICR_SQRT(q->rs[j]);
    }
    /* Cholesky, right-looking: row k of R, then the trailing rows' update */
    for (int k = 0; k < NU_D; ++k) {
        c_float *rk = U + k * NU_D, d = rk[k], inv;
        if (!(d > tol)) return 0;
        d = ICR_SQRT(d);
        inv = 1.0 / d;
        rk[k] = d;
        ICR_UNROLL
        for (int j = k + 1; j < NU_D; ++j) rk[j] *= inv;
        for (int i = k + 1; i < NU_D; ++i) {
            c_float *ri = U + i * NU_D, rki = rk[i];
            if (rki == 0.0) continue; /* nothing to update */
            ICR_UNROLL
            for (int j = i; j < NU_D; ++j) ri[j] -= rki * rk[j];
        }
    }
    /* R^-1 in place, bottom-up: row i of R^-1 is -(R_i,i+1: R^-1_i+1:) / R_ii, from the rows
     * below, already inverted, and row i of R, still there */
    for (int i = NU_D - 1; i >= 0; --i) {
        c_float *ri = U + i * NU_D, inv = 1.0 / ri[i];
        for (int j = i + 1; j < NU_D; ++j) tmp[j] = 0.0;
        for (int k = i + 1; k < NU_D; ++k) {
            const c_float *rk = U + k * NU_D, rik = ri[k];
            if (rik == 0.0) continue;
            ICR_UNROLL
            for (int j = k; j < NU_D; ++j) tmp[j] += rik * rk[j];
        }
        ri[i] = inv;
        for (int j = i + 1; j < NU_D; ++j) ri[j] = -tmp[j] * inv;
    }
    return 1;
}

/* R^-1 x in place (x in DAQP's order; row i of R^-1 reads x_i.. only). */
static void dq_rinv(const icr_daqp *q, c_float *x) {
    for (int j = 0; j < MS; ++j) x[j] /= q->rs[j];
    for (int i = 0; i < NU_D; ++i) {
        const c_float *ri = q->U + i * NU_D;
        c_float *t = x + MS, acc = 0.0;
        ICR_UNROLL
        for (int j = i; j < NU_D; ++j) acc += ri[j] * t[j];
        t[i] = acc;
    }
}

/* The Gram matrix of the two rows of R^-1 that a two-entry row of A combines (cached: the
 * rows of one stage's polygon come one after another and share it). */
typedef struct {
    int pair;
    c_float g11, g12, g22;
} dq_gram;

/* Row g of M when A's row g has two entries, both on coupled columns c1 < c2 (a polygon
 * row: one stage's two inputs): its norm from the Gram matrix of R^-1's rows c1, c2 first,
 * so that the normalised row is formed in one pass, a1 sc R^-1_c1 + a2 sc R^-1_c2. 0 (then
 * the row is formed entry by entry, dq_row) where the two nearly cancel (the Gram form would
 * lose digits) or the row is zero. */
static int dq_pair_row(icr_state *st, int g, dq_gram *gr, c_float *sc_out) {
    icr_daqp *q = &st->dq;
    const int k = icr_dq_gptr[g], c1 = icr_dq_gcol[k] - MS, c2 = icr_dq_gcol[k + 1] - MS;
    const c_float a1 = st->o_ax[icr_dq_gax[k]], a2 = st->o_ax[icr_dq_gax[k + 1]];
    const c_float *r1 = q->U + c1 * NU_D, *r2 = q->U + c2 * NU_D;
    c_float *mu = q->M + g * NZ + MS, s, sum, sc, al, be;
    if (gr->pair != icr_dq_gpair[g]) {
        c_float g11 = 0.0, g12 = 0.0, g22 = 0.0;
        ICR_UNROLL
        for (int j = c1; j < c2; ++j) g11 += r1[j] * r1[j];
        ICR_UNROLL
        for (int j = c2; j < NU_D; ++j) {
            g11 += r1[j] * r1[j];
            g12 += r1[j] * r2[j];
            g22 += r2[j] * r2[j];
        }
        gr->pair = icr_dq_gpair[g];
        gr->g11 = g11;
        gr->g12 = g12;
        gr->g22 = g22;
    }
    sum = a1 * a1 * gr->g11 + a2 * a2 * gr->g22;
    s = sum + 2.0 * a1 * a2 * gr->g12;
    if (!(s > 0.01 * sum)) return 0;
    sc = 1.0 / ICR_SQRT(s);
    al = a1 * sc;
    be = a2 * sc;
    ICR_UNROLL
    for (int j = c1; j < c2; ++j) mu[j] = al * r1[j];
    ICR_UNROLL
    for (int j = c2; j < NU_D; ++j) mu[j] = al * r1[j] + be * r2[j];
    *sc_out = sc;
    return 1;
}

/* Row g of M = A R^-1 into DAQP's row-major M (its entries off the row's pattern are never
 * written: zero since init), normalised to unit norm (DAQP's normalize_M); its scaling, or 0
 * for a zero row (|row|^2 < zero_tol: left as it is). */
static c_float dq_row(icr_state *st, int g, c_float zero_tol, dq_gram *gr) {
    icr_daqp *q = &st->dq;
    c_float *m = q->M + g * NZ, *mu = m + MS, s = 0.0, sc;
    const int b = icr_dq_gptr[g], e = icr_dq_gptr[g + 1];
    int k = b, c0 = NU_D;
    if (icr_dq_gpair[g] >= 0 && dq_pair_row(st, g, gr, &sc)) return sc;
    for (; k < e && icr_dq_gcol[k] < MS; ++k) { /* t_c = rs_c z_c */
        const int c = icr_dq_gcol[k];
        c_float x = st->o_ax[icr_dq_gax[k]] / q->rs[c];
        m[c] = x;
        s += x * x;
    }
    if (k < e) { /* the coupled columns: the sum of A's entries times rows of R^-1 */
        const c_float a = st->o_ax[icr_dq_gax[k]], *ri;
        c0 = icr_dq_gcol[k] - MS;
        ri = q->U + c0 * NU_D;
        ICR_UNROLL
        for (int j = c0; j < NU_D; ++j) mu[j] = a * ri[j];
        for (++k; k < e; ++k) {
            const int c = icr_dq_gcol[k] - MS;
            const c_float a2 = st->o_ax[icr_dq_gax[k]];
            ri = q->U + c * NU_D;
            ICR_UNROLL
            for (int j = c; j < NU_D; ++j) mu[j] += a2 * ri[j];
        }
        ICR_UNROLL
        for (int j = c0; j < NU_D; ++j) s += mu[j] * mu[j];
    }
    if (s < zero_tol) return 0.0;
    sc = 1.0 / ICR_SQRT(s);
    for (k = b; k < e && icr_dq_gcol[k] < MS; ++k) m[icr_dq_gcol[k]] *= sc;
    ICR_UNROLL
    for (int j = c0; j < NU_D; ++j) mu[j] *= sc;
    return sc;
}

/* This QP as DAQP's LDP, into DAQP's workspace; DAQP_EXIT_INFEASIBLE if a row's bounds cross
 * (as DAQP's own update checks), else 0. */
static int dq_load(icr_state *st) {
    icr_daqp *q = &st->dq;
    DAQPWorkspace *wk = &q->work;
    const c_float zero_tol = wk->settings->zero_tol, primal_tol = wk->settings->primal_tol;
    c_float *v = q->v;
    dq_gram gram = {-1, 0.0, 0.0, 0.0};
    for (int j = 0; j < NZ; ++j) q->q[j] = st->o_q[icr_dq_perm[j]];
    for (int j = 0; j < MS; ++j) q->coef[j] = st->o_ax[icr_dq_bax[j]];
    /* v = R^-T q: v_s = q_s / rs, v_u = (R^-1)' q_u (row by row of R^-1) */
    for (int j = 0; j < MS; ++j) v[j] = q->q[j] / q->rs[j];
    for (int j = MS; j < NZ; ++j) v[j] = 0.0;
    for (int i = 0; i < NU_D; ++i) {
        const c_float *ri = q->U + i * NU_D, qi = q->q[MS + i];
        ICR_UNROLL
        for (int j = i; j < NU_D; ++j) v[MS + j] += ri[j] * qi;
    }
    /* bounds in DAQP's order (into d, shifted below); a bound row a z_j in [l, u] is t_j = f a z_j, f = R_jj / a:
     * t_j in [f l, f u], the ends swapped when f < 0 (a < 0); infinities stay infinite */
    for (int r = 0; r < NC; ++r) {
        int d = icr_dq_row[r];
        if (d < MS) {
            c_float f = q->rs[d] / q->coef[d];
            c_float lf = st->o_l[r] <= -1e30 ? (f > 0.0 ? -1e30 : 1e30) : st->o_l[r] * f;
            c_float uf = st->o_u[r] >= 1e30 ? (f > 0.0 ? 1e30 : -1e30) : st->o_u[r] * f;
            q->dlower[d] = f > 0.0 ? lf : uf;
            q->dupper[d] = f > 0.0 ? uf : lf;
        } else {
            q->dlower[d] = st->o_l[r];
            q->dupper[d] = st->o_u[r];
        }
    }
    /* DAQP's update_d for the simple bounds (Rinv = I: d = b + v); as DAQP's update: crossed
     * bounds are infeasible, equal ones an equality (kept active); a row immutable last time
     * (zero or equal) that is neither now is a free row again */
    for (int j = 0; j < MS; ++j) {
        c_float diff = q->dupper[j] - q->dlower[j];
        q->dupper[j] += v[j];
        q->dlower[j] += v[j];
        if (q->sense[j] & DAQP_IMMUTABLE) q->sense[j] = 0;
        if (diff < -primal_tol) return DAQP_EXIT_INFEASIBLE;
        if (diff < zero_tol) q->sense[j] |= DAQP_ACTIVE + DAQP_IMMUTABLE;
    }
    /* the general rows: M's row (normalised), DAQP's update_d with M v = A H^-1 q = A w
     * (w = R^-1 v: A's few entries a row, not M's), the same checks */
    memcpy(q->q, v, sizeof q->q); /* (q has served: w = H^-1 q in its place) */
    dq_rinv(q, q->q);
    for (int g = 0; g < NG; ++g) {
        const int d = MS + g;
        c_float mv = 0.0, sc = dq_row(st, g, zero_tol, &gram), diff = q->dupper[d] - q->dlower[d];
        for (int k = icr_dq_gptr[g]; k < icr_dq_gptr[g + 1]; ++k)
            mv += st->o_ax[icr_dq_gax[k]] * q->q[icr_dq_gcol[k]];
        if (sc == 0.0) { /* a zero row: ignored, as DAQP does */
            q->sense[d] = DAQP_IMMUTABLE;
            sc = 1.0;
        } else {
            if (q->sense[d] & DAQP_IMMUTABLE) q->sense[d] = 0;
            if (diff < -primal_tol) return DAQP_EXIT_INFEASIBLE;
            if (diff < zero_tol) q->sense[d] |= DAQP_ACTIVE + DAQP_IMMUTABLE;
        }
        q->scaling[d] = sc;
        q->dupper[d] = (q->dupper[d] + mv) * sc;
        q->dlower[d] = (q->dlower[d] + mv) * sc;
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
 * optimum into an inexact one, still > 0: solved here either way.) DAQP refines x = u - v
 * on the problem with unnormalised rows, with the multipliers scaled back; here it refines
 * u on the LDP itself (normalised rows, scaling = 1, bounds d = (b + M v) scaling): the
 * residuals M u - d = (A R^-1 t - b) scaling are the ones DAQP scales, so the step is the
 * same; then x = u - v and the multipliers are scaled back. No unnormalised copy of M or of
 * the bounds. */
static int dq_ldp(DAQPWorkspace *w) {
    int flag;
    w->outer_iter = 1;
    flag = daqp_ldp(w);
    if (flag > 0) {
        c_float *scaling = w->scaling;
        w->scaling = NULL;
        daqp_refine_primal(w); /* of u (x is u until ldp2qp_solution) */
        ldp2qp_solution(w);    /* x = u - v */
        w->scaling = scaling;
        for (int i = 0; i < w->n_active; ++i) w->lam_star[i] *= scaling[w->WS[i]];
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
        /* a spent budget keeps the working set reached: the next sample's QP, much the same,
         * goes on from it, so that one needing more than the budget ends within a few
         * samples instead of starting over each time */
        q->cold = flag != ICR_DQ_BUDGET_SPENT;
        return flag;
    }
    /* t: DAQP's x; z = R^-1 t, back into the QP's order */
    dq_rinv(q, w->x);
    for (int j = 0; j < NZ; ++j) z[icr_dq_perm[j]] = w->x[j];
    /* the multipliers of DAQP's rows before their normalisation (ldp2qp_solution scaled
     * lam_star back), zero off the working set and, as DAQP reports them, where a mutable
     * hard row's has the wrong sign (within dual_tol); then the QP's rows (OSQP's sign: > 0
     * at an upper bound); a bound row a z_j is t_j = R_jj z_j */
    memset(y, 0, sizeof(c_float) * NC);
    for (int i = 0; i < w->n_active; ++i) {
        const int id = w->WS[i], sn = q->sense[id];
        const c_float lam = w->lam_star[i];
        int wrong = (sn & DAQP_LOWER) ? lam > 0.0 : lam < 0.0;
        c_float l = (!(sn & (DAQP_IMMUTABLE | DAQP_SOFT)) && wrong) ? 0.0 : lam;
        y[icr_dq_qrow[id]] = id < MS ? l * q->rs[id] / q->coef[id] : l;
    }
    return flag;
}
