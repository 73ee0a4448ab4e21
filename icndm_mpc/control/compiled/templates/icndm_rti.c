/*
 * icndm_rti.c -- the compiled RTI step (template of icndm_mpc.control.compiled; read icndm_rti.h).
 *
 * The same sample as icndm_mpc.control.rti.RTIController.step (MPCBase.step): the prediction
 * of the measurement and the plausibility screen, the disturbance estimate, the delay
 * prediction with the last command (re-projected when the circle shrank), warm start (the
 * previous solution shifted), linearisation and QP assembly (icr_qp: CasADi-generated C), the
 * certified current tightening, the QP solver (DAQP through icndm_rti_daqp.c, or OSQP's
 * generated code), the flagged fallback on a failed QP, the projection onto the voltage
 * circle. All of its state is the caller's workspace (icndm_rti_internal.h).
 */
#include <math.h>
#include <string.h>

#include "icndm_rti_internal.h"
#if !ICNDM_RTI_DAQP
#include "osqp.h"
#include "icr_workspace.h" /* OSQP's generated solver icr_solver: static, one per library */
#endif

/* the state fits the caller's workspace (ICNDM_RTI_WORKSPACE_SIZE is generated as a bound) */
_Static_assert(sizeof(icr_state) <= ICNDM_RTI_WORKSPACE_SIZE,
               "icr_state does not fit icndm_rti_workspace: regenerate the sources");

int icr_qp(const icr_real **arg, icr_real **res, icr_int *iw, icr_real *w, int mem);
int icr_F(const icr_real **arg, icr_real **res, icr_int *iw, icr_real *w, int mem);

extern const icr_real icr_Dz[ICR_NZ]; /* Ruiz scaling of the variables: z / limits = Dz z' */
extern const icr_real icr_Ec_cur[ICNDM_RTI_N]; /* Ruiz scaling of the current-limit rows */

#define NX ICNDM_RTI_NX
#define NU ICNDM_RTI_NU
#define NE ICNDM_RTI_NE
#define N ICNDM_RTI_N
#define NUH ICR_NUH
#define NXH ICR_NXH

#ifndef ICR_CYCLE
#define ICR_CYCLE 0.9 /* a full step above this fraction of the last one: halve the limit */
#endif

/* The QP solver's status of a solved QP (DAQP's exit flags > 0 are reported as 1). */
#if ICNDM_RTI_DAQP
#define ICR_SOLVED 1
#else
#define ICR_SOLVED OSQP_SOLVED
#endif

#ifdef ICNDM_RTI_CLOCK
double ICNDM_RTI_CLOCK(void); /* monotonic seconds, supplied by the caller's build */
#endif

/* F(x, [u, w]) of the prediction model, without the disturbance. */
static int model_step(icr_state *st, const icr_real *x, const icr_real *u, const icr_real *w,
                      icr_real *out) {
    icr_real uw[NU + NE];
    const icr_real *arg[ICR_F_SZ_ARG > 2 ? ICR_F_SZ_ARG : 2];
    icr_real *res[ICR_F_SZ_RES > 1 ? ICR_F_SZ_RES : 1];
    memcpy(uw, u, sizeof(icr_real) * NU);
    memcpy(uw + NU, w, sizeof(icr_real) * NE);
    arg[0] = x;
    arg[1] = uw;
    res[0] = out;
    return icr_F(arg, res, st->f_iw, st->f_w, 0);
}

/* Monotonic seconds from the caller's clock (ICNDM_RTI_CLOCK), else 0: the library reads no
 * clock of its own (the harness times the step around the call). */
static double now(void) {
#ifdef ICNDM_RTI_CLOCK
    return ICNDM_RTI_CLOCK();
#else
    return 0.0;
#endif
}

static int all_finite(const icr_real *v, int n) {
    for (int i = 0; i < n; ++i)
        if (!isfinite(v[i])) return 0;
    return 1;
}

/* The state in ws, initialised with the defaults if it never was: NULL if that fails. */
static icr_state *state_of(icndm_rti_workspace *ws) {
    icr_state *st = (icr_state *)ws;
    if (!ws) return (icr_state *)0;
    if (!ICR_LIVE(st) && icndm_rti_init(ws, &icndm_rti_defaults) != ICNDM_RTI_OK)
        return (icr_state *)0;
    return st;
}

void icndm_rti_fail_next(icndm_rti_workspace *ws, int n) {
    icr_state *st = state_of(ws);
    if (st) st->inject = n > 0 ? n : 0;
}

static void reset(icr_state *st) {
    memset(st->u_last, 0, sizeof st->u_last);
    memset(st->u_applied, 0, sizeof st->u_applied);
    memset(st->y_prev, 0, sizeof st->y_prev);
    memset(st->w_prev, 0, sizeof st->w_prev);
    memset(st->pred_next, 0, sizeof st->pred_next);
    memset(st->dist, 0, sizeof st->dist);
    memset(st->plan, 0, sizeof st->plan);
    memset(st->plan_used, 0, sizeof st->plan_used);
    memset(st->zs, 0, sizeof st->zs);
    memset(st->ys, 0, sizeof st->ys);
    memset(st->xtp, 0, sizeof st->xtp);
    st->have_prev = st->have_plan = st->plan_pos = st->failures = st->have_z = 0;
    st->implausible_run = st->implausible_total = 0;
    st->reanchor_total = 0;
    memset(st->w_good, 0, sizeof st->w_good);
    st->w_have = st->w_run = st->w_total = st->w_flag_prev = 0;
    st->w_gap = 1;
    st->u_issued_radius = ICNDM_RTI_U_MAX;
#if ICNDM_RTI_DAQP
    st->dq.cold = 1; /* nor a working set */
#else
    /* a reset run must not inherit an adapted rho (the Python RTI sets OSQP up anew) */
    if (icr_solver.settings->rho != st->rho0) osqp_update_rho(&icr_solver, st->rho0);
#endif
    icr_monitor_reset(st); /* and the calibrated tube */
}

void icndm_rti_reset(icndm_rti_workspace *ws) {
    icr_state *st = (icr_state *)ws;
    if (ws && ICR_LIVE(st)) reset(st);
}

int icndm_rti_init(icndm_rti_workspace *ws, const icndm_rti_settings *s) {
    icr_state *st = (icr_state *)ws;
    int inject;
    int bad;
    if (!ws || !s) return ICNDM_RTI_BAD_SETTINGS;
    bad = icr_settings_check(s);
    if (bad != 0) return bad;
#if !ICNDM_RTI_DAQP
    {
        OSQPSettings os;
        icr_real rho0 = ICR_LIVE(st) ? st->rho0 : icr_solver.settings->rho;
        os = *icr_solver.settings;
        os.eps_abs = s->osqp_eps_abs;
        os.eps_rel = s->osqp_eps_rel;
        os.max_iter = s->osqp_max_iter;
        if (osqp_update_settings(&icr_solver, &os) != 0) return ICNDM_RTI_BAD_SETTINGS;
        st->rho0 = rho0;
    }
#endif
    /* the injection hook survives a re-init, as it survives reset */
    inject = ICR_LIVE(st) ? st->inject : 0;
    if (!ICR_LIVE(st)) {
        icr_real rho0 = st->rho0;
        memset(st, 0, sizeof *st);
        st->rho0 = rho0;
#if ICNDM_RTI_DAQP
        icr_daqp_init(st);
#endif
    }
    st->S = *s;
    st->inject = inject;
    st->tighten = 0;
    for (int k = 0; k < N; ++k) {
        /* as the Python RTI: E_k (1 - t_k^2), subtracted from the scaled upper bound */
        st->cur_shift[k] = icr_Ec_cur[k] * st->S.current_tightening[k];
        if (st->S.current_tightening[k] != 0.0) st->tighten = 1;
    }
    st->magic = ICR_MAGIC;
    st->self = st;
    reset(st);
    return ICNDM_RTI_OK;
}

int icndm_rti_layout(int *out, int n) {
    const int v[ICNDM_RTI_N_LAYOUT] = {
        ICNDM_RTI_LAYOUT_VERSION, (int)sizeof(icndm_rti_settings), (int)sizeof(icndm_rti_info),
        ICNDM_RTI_WORKSPACE_SIZE, NX, NU, NE, N, ICNDM_RTI_DAQP,
        ICNDM_RTI_OK, ICNDM_RTI_FALLBACK, ICNDM_RTI_BAD_MEASUREMENT, ICNDM_RTI_BAD_REFERENCE,
        ICNDM_RTI_BAD_EXOGENOUS, ICNDM_RTI_SOLVER_ERROR, ICNDM_RTI_BAD_SETTINGS,
        ICNDM_RTI_BAD_LIMIT, ICNDM_RTI_BAD_APPLIED, ICNDM_RTI_IMPLAUSIBLE,
        ICNDM_RTI_MSG_OK, ICNDM_RTI_MSG_SOLVER, ICNDM_RTI_MSG_INJECTED,
        ICNDM_RTI_MSG_OUTSIDE_ENVELOPE, ICNDM_RTI_MSG_OUTSIDE_DATA, ICNDM_RTI_MSG_TUBE_AT_LIMIT,
        (int)sizeof(icndm_rti_monitor_stats)};
    for (int i = 0; i < n && i < ICNDM_RTI_N_LAYOUT; ++i) out[i] = v[i];
    return ICNDM_RTI_N_LAYOUT;
}

/* ---- fault handling: every return writes info->status; the inputs' own screens; the
 * recovery after a failed QP (MPCBase._apply, plausibility.applied_plausible,
 * clip_reference; the ranges are generated from icndm_mpc's constants) ---- */

static int ended(icndm_rti_info *info, int rc) {
    info->status = rc;
    return rc;
}

/* Whether an applied voltage lies within ICNDM_RTI_APPLIED_RANGE * U_MAX. */
static int applied_plausible(const icr_real *a) {
    icr_real lim = (icr_real)ICNDM_RTI_APPLIED_RANGE * ICNDM_RTI_U_MAX, aa = 0.0;
    for (int i = 0; i < NU; ++i) aa += a[i] * a[i];
    return aa <= lim * lim; /* an overflow to inf is out of range */
}

/* ref scaled onto the circle of ICNDM_RTI_REFERENCE_RANGE * I_MAX into out when it is
 * longer: 1 if so (the norm computed without overflow for a reference of 1e300 A). */
static int clip_reference(const icr_real *ref, icr_real *out) {
    icr_real lim = (icr_real)ICNDM_RTI_REFERENCE_RANGE * ICNDM_RTI_I_MAX, m = 0.0, ss = 0.0, f;
    int i;
    memcpy(out, ref, sizeof(icr_real) * NX);
    for (i = 0; i < NX; ++i)
        if (ICR_FABS(ref[i]) > m) m = ICR_FABS(ref[i]);
    if (m <= 0.0) return 0;
    for (i = 0; i < NX; ++i) ss += (ref[i] / m) * (ref[i] / m);
    if (m * ICR_SQRT(ss) <= lim) return 0;
    f = lim / (m * ICR_SQRT(ss));
    for (i = 0; i < NX; ++i) out[i] = ref[i] * f;
    return 1;
}

/* After a failed QP, as a drive's firmware would: no warm start, a cold solver, no estimate.
 * (The DAQP adapter keeps its working set after a spent iteration budget: see
 * icr_daqp_solve.) */
static void recover(icr_state *st, int qp_status) {
    memset(st->zs, 0, sizeof st->zs);
    memset(st->ys, 0, sizeof st->ys);
    memset(st->xtp, 0, sizeof st->xtp);
    st->have_z = 0;
    memset(st->dist, 0, sizeof st->dist);
#if ICNDM_RTI_DAQP
    if (qp_status != ICR_DQ_BUDGET_SPENT) st->dq.cold = 1;
#else
    (void)qp_status;
    if (icr_solver.settings->rho != st->rho0) osqp_update_rho(&icr_solver, st->rho0);
#endif
}

/* ---- end of fault handling ---- */

static int usable(int status) {
#if ICNDM_RTI_DAQP
    return status == ICR_SOLVED;
#else
    /* solved, solved inaccurate, iteration limit: the iterate is used */
    return status == OSQP_SOLVED || status == OSQP_SOLVED_INACCURATE ||
           status == OSQP_MAX_ITER_REACHED;
#endif
}

/* Largest change of a scaled input (fraction of u_max) between z_new and z_old. */
static icr_real input_step(const icr_real *z_new, const icr_real *z_old) {
    icr_real m = 0.0;
    for (int i = 0; i < NUH; ++i) {
        icr_real v = ICR_FABS((z_new[i] - z_old[i]) * icr_Dz[i]);
        if (v > m) m = v;
    }
    return m;
}

/* z_new <- z_old + a (z_new - z_old), entry by entry. */
static void damp(icr_real *z_new, const icr_real *z_old, int n, icr_real a) {
    for (int i = 0; i < n; ++i) z_new[i] = z_old[i] + a * (z_new[i] - z_old[i]);
}

/* |F(x0, u_0, w) + d - x_1| in A: the model's own next state under the solution's first input
 * against the QP's linearised one (scaled z; xc: the condensed form's predicted states). A
 * failed model evaluation is no agreement (-1 is returned and read as not within). */
static icr_real prediction_gap(icr_state *st, const icr_real *x0, const icr_real *zc,
                               const icr_real *xc, const icr_real *w, const icr_real *d) {
    icr_real u0[NU], f[NX], e2 = 0.0;
    for (int i = 0; i < NU; ++i) u0[i] = (zc[i] * icr_Dz[i]) * ICNDM_RTI_U_MAX;
    if (model_step(st, x0, u0, w, f) != 0) return -1.0;
    for (int i = 0; i < NX; ++i) {
#if ICNDM_RTI_CONDENSED
        icr_real e = f[i] + d[i] - xc[i] * ICNDM_RTI_I_MAX;
        (void)zc;
#else
        icr_real e = f[i] + d[i] - (zc[NUH + i] * icr_Dz[NUH + i]) * ICNDM_RTI_I_MAX;
        (void)xc;
#endif
        e2 += e * e;
    }
    return ICR_SQRT(e2);
}

/* The linearisation point of the current QP (scaled z, y; predicted states / i_max). */
typedef struct {
    icr_real z[ICR_NZ], y[ICR_NCON], x[NXH];
} icr_point;

/* One solve from x0 (an RTI step, or SQP iterations to sqp_tol): 1 and the st->plan on success.
 * Each QP is linearised at the last iterate; with sqp_step_limit > 0 the step from one
 * iterate to the next is scaled back so that no input moves by more than that fraction of
 * u_max (a step limit: the globalisation of the SQP). */
static int solve(icr_state *st, const icr_real *x0, const icr_real *u_prev, const icr_real *d,
                 const icr_real *w, const icr_real *ref, icr_real rho, icndm_rti_info *info) {
    const icr_real *arg[ICR_QP_SZ_ARG > 10 ? ICR_QP_SZ_ARG : 10];
    icr_real *res[ICR_QP_SZ_RES > 10 ? ICR_QP_SZ_RES : 10];
    icr_real mode = st->have_z ? 1.0 : 0.0, step = 0.0, last_step = 0.0;
    icr_real limit = st->S.sqp_step_limit;
    icr_real zc[ICR_NZ], yc[ICR_NCON], xc[NXH];
    icr_point lin;
    int status = 0;
    int iters = 0, qps = 0, converged = 0;
    double t0, t1;
    memcpy(zc, st->zs, sizeof zc);
    memcpy(yc, st->ys, sizeof yc);
    memcpy(xc, st->xtp, sizeof xc);
    arg[0] = x0; arg[1] = zc; arg[2] = yc; arg[3] = xc; arg[4] = w; arg[5] = d;
    arg[6] = ref; arg[7] = u_prev; arg[8] = &mode; arg[9] = &rho;
    res[0] = st->o_px; res[1] = st->o_ax; res[2] = st->o_l; res[3] = st->o_u; res[4] = st->o_q;
    res[5] = st->o_zws; res[6] = st->o_yws; res[7] = st->o_G; res[8] = st->o_g; res[9] = st->o_xl;
    for (int it = 0; it <= st->S.sqp_iterations; ++it) {
        t0 = now();
        if (icr_qp(arg, res, st->qp_iw, st->qp_w, 0) != 0) { status = 0; break; }
        if (st->tighten) /* the certified tube: the current rows' upper bounds, every QP */
            for (int k = 0; k < N; ++k) st->o_u[ICR_ROW_CUR + k] -= st->cur_shift[k];
        t1 = now();
        info->t_qp_data += t1 - t0;
        /* the point this QP is linearised at (the shifted warm start, then the iterate) */
        memcpy(lin.z, st->o_zws, sizeof lin.z);
        memcpy(lin.y, st->o_yws, sizeof lin.y);
#if ICNDM_RTI_CONDENSED
        memcpy(lin.x, st->o_xl, sizeof lin.x);
#endif
        /* later SQP iterations of the sparse form: q is unchanged, OSQP goes on from its
         * last iterate (as the Python RTI); the condensed q moves with the linearisation */
#if ICNDM_RTI_DAQP
        {
            int dq_iters = 0;
            int flag = icr_daqp_solve(st, zc, yc, &dq_iters);
            info->t_qp += now() - t1;
            /* DAQP's exit flags > 0 (optimal, soft optimal, inexact) are solved; failures < 0 */
            status = flag > 0 ? ICR_SOLVED : flag;
            iters += dq_iters;
            ++qps;
            if (flag < 0) break;
        }
#else
        osqp_update_data_vec(&icr_solver, (it == 0 || ICNDM_RTI_CONDENSED) ? st->o_q : OSQP_NULL,
                             st->o_l, st->o_u);
        osqp_update_data_mat(&icr_solver, ICNDM_RTI_CONDENSED ? st->o_px : OSQP_NULL, OSQP_NULL,
                             ICNDM_RTI_CONDENSED ? ICR_NNZ_P : 0, st->o_ax, OSQP_NULL, ICR_NNZ_A);
        if (it == 0) osqp_warm_start(&icr_solver, st->o_zws, st->o_yws);
        osqp_solve(&icr_solver);
        info->t_qp += now() - t1;
        status = (int)icr_solver.info->status_val;
        iters += (int)icr_solver.info->iter;
        ++qps;
        memcpy(zc, icr_solver.solution->x, sizeof zc);
        memcpy(yc, icr_solver.solution->y, sizeof yc);
#endif
#if ICNDM_RTI_CONDENSED
        /* the predicted states of the solution, scaled: the next linearisation trajectory */
        for (int r = 0; r < NXH; ++r) {
            icr_real acc = st->o_g[r];
            for (int c = 0; c < NUH; ++c) acc += st->o_G[r + c * NXH] * zc[c];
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
            icr_real a = limit / step;
            damp(zc, lin.z, ICR_NZ, a);
            damp(yc, lin.y, ICR_NCON, a);
#if ICNDM_RTI_CONDENSED
            damp(xc, lin.x, NXH, a);
#endif
        }
        if (st->S.sqp_tol > 0.0 && it > 0 && step <= st->S.sqp_tol) {
            converged = 1;
            break;
        }
        /* the model's next state under the plan's first input against the QP's linearised
         * one, the first QP's included: within sqp_prediction_tol the linearisation holds
         * where the tube's first stage is judged (a step of the reference iterates) */
        if (st->S.sqp_prediction_tol > 0.0) {
            icr_real gap = prediction_gap(st, x0, zc, xc, w, d);
            if (gap >= 0.0 && gap <= st->S.sqp_prediction_tol) {
                converged = 1;
                break;
            }
        }
    }
    info->qp_status = (int)status;
    info->iterations = iters;
    info->qps = qps;
    info->step = step;
    info->converged = converged;
    if (!usable(status) || !all_finite(zc, ICR_NZ)) {
        info->message = ICNDM_RTI_MSG_SOLVER;
        return 0;
    }
    memcpy(st->zs, zc, sizeof st->zs);
    memcpy(st->ys, yc, sizeof st->ys);
    memcpy(st->xtp, xc, sizeof st->xtp);
    st->have_z = 1;
    for (int i = 0; i < NUH; ++i) st->plan[i] = (zc[i] * icr_Dz[i]) * ICNDM_RTI_U_MAX;
#if ICNDM_RTI_CONDENSED
    for (int i = 0; i < NXH; ++i) info->x_pred[i] = xc[i] * ICNDM_RTI_I_MAX;
#else
    for (int i = 0; i < NXH; ++i)
        info->x_pred[i] = (zc[NUH + i] * icr_Dz[NUH + i]) * ICNDM_RTI_I_MAX;
#endif
    info->message = status == ICR_SOLVED ? ICNDM_RTI_MSG_OK : ICNDM_RTI_MSG_SOLVER;
    return all_finite(st->plan, NUH);
}

int icndm_rti_solve_from(icndm_rti_workspace *ws, const icr_real *x0, const icr_real *u_prev,
                         const icr_real *w, const icr_real *ref, const icr_real *d, icr_real u_max,
                         icr_real *plan_out, icndm_rti_info *info) {
    icndm_rti_info scratch;
    icr_state *st = state_of(ws);
    if (!info) info = &scratch;
    if (!st) return ended(info, ICNDM_RTI_BAD_SETTINGS);
    if (!all_finite(x0, NX) || !all_finite(u_prev, NU) || !all_finite(d, NX))
        return ended(info, ICNDM_RTI_BAD_MEASUREMENT);
    if (!all_finite(ref, NX)) return ended(info, ICNDM_RTI_BAD_REFERENCE);
    if (!all_finite(w, NE)) return ended(info, ICNDM_RTI_BAD_EXOGENOUS);
    if (!(u_max > 0.0) || !isfinite(u_max)) return ended(info, ICNDM_RTI_BAD_LIMIT);
    info->t_qp_data = info->t_qp = 0.0;
    if (!solve(st, x0, u_prev, d, w, ref, u_max / ICNDM_RTI_U_MAX, info)) {
        info->status = ICNDM_RTI_FALLBACK;
        return ICNDM_RTI_FALLBACK;
    }
    memcpy(plan_out, st->plan, sizeof st->plan);
    info->status = ICNDM_RTI_OK;
    return ICNDM_RTI_OK;
}

/* u scaled onto the circle of radius r if outside it (in place; MPCBase._in_circle). */
static void in_circle(icr_real *u, icr_real r) {
    icr_real norm = ICR_SQRT(u[0] * u[0] + u[1] * u[1]);
    if (norm > r) {
        icr_real f = r / norm;
        for (int i = 0; i < NU; ++i) u[i] *= f;
    }
}

/* The model's prediction of this measurement, F(y_prev, u_a, w_prev) without the disturbance
 * (MPCBase._prediction_of_measurement); 0 where there is none (first sample, or not needed).
 * applied (may be NULL): the voltage that acted on [t_{k-1}, t_k) as the plant reports it. */
static int predict_measurement(icr_state *st, const icr_real *applied, icr_real *p) {
    if (!st->have_prev) return 0;
    if (applied) model_step(st, st->y_prev, applied, st->w_prev, p);
    else if (st->S.delay_compensation) memcpy(p, st->pred_next, sizeof(icr_real) * NX);
    else if (st->S.disturbance_estimator || st->S.plausibility_check)
        model_step(st, st->y_prev, st->u_applied, st->w_prev, p);
    else return 0;
    return 1;
}

/* The sensor-gain secant v = ((1 + h) F(y_prev / (1 + h)) - p) / h with the inputs of p
 * (MPCBase._gain_secant; h = GAIN_STEP of icndm_mpc.control.monitor). */
static void gain_secant(icr_state *st, const icr_real *applied, const icr_real *p,
                        icr_real *v) {
    const icr_real h = 0.05;
    icr_real ys[NX], fs[NX];
    int i;
    for (i = 0; i < NX; ++i) ys[i] = st->y_prev[i] / (1.0 + h);
    model_step(st, ys, applied ? applied : st->u_applied, st->w_prev, fs);
    for (i = 0; i < NX; ++i) v[i] = ((1.0 + h) * fs[i] - p[i]) / h;
}

/* |F(y_prev, u_a, w_prev + e) - p|, e = speed_tolerance on the first exogenous input (the
 * speed): the residual a speed measured off by its declared error explains
 * (MPCBase._speed_allowed). */
static icr_real speed_allowance(icr_state *st, const icr_real *applied, const icr_real *p) {
    icr_real we[NE], fs[NX], ee = 0.0;
    int i;
    memcpy(we, st->w_prev, sizeof we);
    we[0] += st->S.speed_tolerance;
    if (model_step(st, st->y_prev, applied ? applied : st->u_applied, we, fs) != 0) return 0.0;
    for (i = 0; i < NX; ++i) ee += (fs[i] - p[i]) * (fs[i] - p[i]);
    ee = ICR_SQRT(ee);
    return isfinite(ee) ? ee : 0.0; /* not finite: the residual is judged as it is */
}

/* Whether y is implausible (PlausibilityCheck.verdict): 2 out of the sensor range, 1 farther
 * from pred (NULL: none) than R = factor reach (u_max + |u_a|) + margin (or a non-finite
 * distance), 0 plausible. */
static int implausible(const icr_state *st, const icr_real *y, const icr_real *pred,
                       icr_real u_max, const icr_real *ua) {
    icr_real yy = 0.0, ee = 0.0, r;
    int i;
    for (i = 0; i < NX; ++i) yy += y[i] * y[i];
    if (st->S.sensor_range > 0.0) {
        icr_real rng = st->S.sensor_range * ICNDM_RTI_I_MAX;
        if (yy > rng * rng) return 2;
    }
    if (!pred) return 0;
    for (i = 0; i < NX; ++i) ee += (y[i] - pred[i]) * (y[i] - pred[i]);
    r = st->S.plausibility_factor * st->S.plausibility_reach *
            (u_max + ICR_SQRT(ua[0] * ua[0] + ua[1] * ua[1])) +
        st->S.plausibility_margin * ICNDM_RTI_I_MAX;
    return !(ee <= r * r); /* a NaN prediction reaches nothing */
}

/* The screen of the exogenous inputs (ExogenousScreen.screen): the w to use into wv; 1 if w
 * was implausible: above exogenous_max (replaced), or moved by more than exogenous_step per
 * sample since the last plausible w (replaced; accepted on the max_implausible-th in a row:
 * then 2, a re-anchoring). */
static int screen_exogenous(icr_state *st, const icr_real *w, icr_real *wv) {
    int out = 0, bad_step = 0, j;
    for (j = 0; j < NE; ++j)
        if (st->S.exogenous_max[j] > 0.0 && ICR_FABS(w[j]) > st->S.exogenous_max[j]) out = 1;
    if (!out && st->w_have)
        for (j = 0; j < NE; ++j)
            if (st->S.exogenous_step[j] > 0.0 &&
                ICR_FABS(w[j] - st->w_good[j]) > st->S.exogenous_step[j] * st->w_gap)
                bad_step = 1;
    memcpy(wv, w, sizeof(icr_real) * NE);
    if (!out && !bad_step) {
        memcpy(st->w_good, w, sizeof st->w_good);
        st->w_have = st->w_gap = 1;
        st->w_run = 0;
        return 0;
    }
    ++st->w_run;
    ++st->w_total;
    if (bad_step && st->w_run >= st->S.max_implausible) { /* the rate bound was wrong */
        memcpy(st->w_good, w, sizeof st->w_good);
        st->w_have = st->w_gap = 1;
        st->w_run = 0;
        return 2;
    }
    ++st->w_gap;
    if (st->w_have) memcpy(wv, st->w_good, sizeof(icr_real) * NE);
    else memset(wv, 0, sizeof(icr_real) * NE); /* first sample: nothing plausible yet */
    return 1;
}

int icndm_rti_step_ctx(icndm_rti_workspace *ws, const icr_real *y, const icr_real *ref,
                       const icr_real *w, icr_real u_max, const icr_real *applied, icr_real *u,
                       icndm_rti_info *info) {
    icndm_rti_info scratch;
    icr_real pred_now[NX], x0[NX], un[NU], ua[NU], yv[NX], p[NX], pd[NX], wv[NE], rv[NX];
    icr_real sv[NX], s_speed;
    int ok, i, have_p, have_v, flagged = 0, w_flag = 0, reanchored = 0, applied_flag = 0;
    icr_state *st;
    if (!info) info = &scratch;
    if (!all_finite(y, NX)) return ended(info, ICNDM_RTI_BAD_MEASUREMENT);
    if (!all_finite(ref, NX)) return ended(info, ICNDM_RTI_BAD_REFERENCE);
    if (!all_finite(w, NE)) return ended(info, ICNDM_RTI_BAD_EXOGENOUS);
    if (!(u_max > 0.0) || !isfinite(u_max)) return ended(info, ICNDM_RTI_BAD_LIMIT);
    if (applied && !all_finite(applied, NU)) return ended(info, ICNDM_RTI_BAD_APPLIED);
    st = state_of(ws);
    if (!st) return ended(info, ICNDM_RTI_BAD_SETTINGS);
    /* a limit equal to the nominal one up to rounding is the nominal one, and so is one above
     * it: the command never leaves the compiled circle */
    if (u_max - ICNDM_RTI_U_MAX >= -ICR_SNAP * ICNDM_RTI_U_MAX) u_max = ICNDM_RTI_U_MAX;
    info->reference_clipped = clip_reference(ref, rv);
    ref = rv;
    if (applied && !applied_plausible(applied)) { /* the command as issued instead */
        applied = (const icr_real *)0;
        applied_flag = 1;
    }
    info->applied_implausible = applied_flag;
    info->recovered = 0;
    memcpy(yv, y, sizeof yv);
    memcpy(wv, w, sizeof wv);
    if (st->S.plausibility_check) w_flag = screen_exogenous(st, w, wv);
    w = wv; /* from here on the screened input */
    info->exogenous_implausible = w_flag != 0;
    info->exogenous_reanchored = w_flag == 2;
    info->exogenous_implausible_total = st->w_total;
    info->reanchored = 0;
    have_p = predict_measurement(st, applied, p);
    info->have_prediction = 0;
    if (st->S.plausibility_check) {
        /* the screen: the prediction with this sample's disturbance estimate */
        if (have_p)
            for (i = 0; i < NX; ++i) pd[i] = p[i] + st->dist[i];
        memcpy(ua, applied ? applied : st->u_applied, sizeof ua);
        flagged = implausible(st, y, have_p ? pd : (const icr_real *)0, u_max, ua);
        if (have_p) memcpy(info->predicted, pd, sizeof pd);
        info->have_prediction = have_p;
        if (!flagged) {
            st->implausible_run = 0;
        } else {
            ++st->implausible_run;
            ++st->implausible_total;
            if (st->implausible_run >= st->S.max_implausible && flagged == 1) {
                /* the prediction failed, not the sensor: accept y, restart the estimate */
                st->implausible_run = 0;
                ++st->reanchor_total;
                reanchored = 1;
                memset(st->dist, 0, sizeof st->dist);
            } else if (st->implausible_run >= st->S.max_implausible) {
                info->implausible = 1;
                info->implausible_run = st->implausible_run;
                info->implausible_total = st->implausible_total;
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
    info->reanchor_total = st->reanchor_total;
    info->implausible_run = st->implausible_run;
    info->implausible_total = st->implausible_total;
    /* the model monitor on the screen's residual (and with it the adaptive tube and the
     * reaction) */
    have_v = st->S.model_monitor && st->S.monitor_reaction == 1 && have_p && !flagged;
    if (have_v) gain_secant(st, applied, p, sv);
    s_speed = st->S.model_monitor && st->S.speed_tolerance > 0.0 && have_p && !flagged
                  ? speed_allowance(st, applied, p)
                  : 0.0;
    icr_monitor_sample(st, y, have_p ? p : (const icr_real *)0, flagged != 0, yv, w,
                       have_v ? sv : (const icr_real *)0, s_speed, info);
    if (st->mon.stopped) memset(rv, 0, sizeof rv); /* the safe reaction: held until reset */
    if (w_flag == 2) {
        /* the speed screen re-anchored: the estimate learnt with the old speed restarts from
         * this sample's residual with the accepted one (MPCBase._restart_estimate) */
        if (st->S.disturbance_estimator && st->have_prev && !flagged) {
            model_step(st, st->y_prev, applied ? applied : st->u_applied, w, pd);
            for (i = 0; i < NX; ++i) st->dist[i] = yv[i] - pd[i];
        } else {
            memset(st->dist, 0, sizeof st->dist);
        }
    } else if (st->S.disturbance_estimator && have_p && !flagged && !st->w_flag_prev &&
               !applied_flag) {
        /* p used the last sample's speed: not learnt from where that one was screened out */
        for (i = 0; i < NX; ++i)
            st->dist[i] += st->S.disturbance_gain * (yv[i] - p[i] - st->dist[i]);
    }
    st->w_flag_prev = w_flag == 1; /* a re-anchoring uses the measured w */
    memcpy(ua, st->u_last, sizeof ua); /* what the plant applies on [t_k, t_{k+1}) */
    if (st->S.delay_compensation) {
        /* the command computed now acts from t_{k+1}: start the horizon at the prediction of
         * x_{k+1} with the command the plant applies on [t_k, t_{k+1}), within this sample's
         * circle */
        if (u_max < st->u_issued_radius) in_circle(ua, u_max);
        model_step(st, yv, ua, w, pred_now);
        for (i = 0; i < NX; ++i) x0[i] = pred_now[i] + st->dist[i];
    } else {
        for (i = 0; i < NX; ++i) x0[i] = yv[i];
    }
    memcpy(info->disturbance, st->dist, sizeof st->dist);
    memcpy(info->x0, x0, sizeof x0);
    info->qp_status = info->iterations = info->qps = info->converged = 0;
    info->step = 0.0;
    info->t_qp_data = info->t_qp = 0.0;
    if (st->inject > 0) {
        --st->inject;
        info->message = ICNDM_RTI_MSG_INJECTED;
        ok = 0;
    } else {
        ok = solve(st, x0, st->u_last, st->dist, w, ref, u_max / ICNDM_RTI_U_MAX, info);
    }
    if (!ok) {
        info->failures = ++st->failures;
        recover(st, info->qp_status);
        info->recovered = 1;
        if (st->failures >= st->S.max_failures) {
            info->status = ICNDM_RTI_SOLVER_ERROR;
            return ICNDM_RTI_SOLVER_ERROR;
        }
        if (st->have_plan && st->plan_pos + 1 < N) {
            ++st->plan_pos;
            memcpy(un, st->plan_used + st->plan_pos * NU, sizeof un);
        } else {
            memcpy(un, st->u_last, sizeof un); /* plan used up: zero voltage change */
        }
        info->status = ICNDM_RTI_FALLBACK;
    } else {
        st->failures = 0;
        info->failures = 0;
        memcpy(st->plan_used, st->plan, sizeof st->plan);
        st->have_plan = 1;
        st->plan_pos = 0;
        memcpy(un, st->plan, sizeof un);
        info->status = ICNDM_RTI_OK;
    }
    /* never command outside the circle (the QP meets the polygon only to its tolerance) */
    in_circle(un, u_max);
    if (st->S.delay_compensation) {
        memcpy(st->pred_next, pred_now, sizeof st->pred_next);
        memcpy(st->u_applied, ua, sizeof st->u_applied);
    } else {
        memcpy(st->u_applied, un, sizeof st->u_applied);
    }
    memcpy(st->u_last, un, sizeof st->u_last);
    st->u_issued_radius = u_max;
    memcpy(st->y_prev, yv, sizeof st->y_prev);
    memcpy(st->w_prev, w, sizeof st->w_prev);
    st->have_prev = 1;
    memcpy(u, un, sizeof un);
    return info->status;
}

int icndm_rti_step(icndm_rti_workspace *ws, const icr_real *y, const icr_real *ref,
                   const icr_real *w, icr_real *u, icndm_rti_info *info) {
    return icndm_rti_step_ctx(ws, y, ref, w, ICNDM_RTI_U_MAX, (const icr_real *)0, u, info);
}
