/*
 * icndm_rti_internal.h -- the layout of icndm_rti_workspace (template of
 * icndm_mpc.control.compiled; not part of the public API: read icndm_rti.h).
 *
 * Everything the step changes is a member of icr_state, which lives in the caller's
 * icndm_rti_workspace; the library's own data are const (the model, the scaling, the QP's
 * patterns). icndm_rti.c (the sample) and icndm_rti_daqp.c (the DAQP adapter) share it.
 */
#ifndef ICNDM_RTI_INTERNAL_H
#define ICNDM_RTI_INTERNAL_H

#include "icndm_rti.h"

#if ICNDM_RTI_DAQP
#include "daqp_version.h" /* ICR_DAQP_VERSION: the DAQP sources this adapter was generated with */
#include "types.h"        /* DAQP's: DAQPWorkspace, DAQPProblem, DAQPSettings, c_float */
#endif

typedef long long int icr_int; /* CasADi's casadi_int in the generated code */
typedef icndm_rti_real icr_real; /* CasADi's casadi_real, DAQP's c_float */

/* libm in the library's precision */
#if ICNDM_RTI_SINGLE
#define ICR_SQRT sqrtf
#define ICR_FABS fabsf
#define ICR_EXP expf
#define ICR_SNAP 1e-6f /* a limit within float rounding of the nominal one is it */
#else
#define ICR_SQRT sqrt
#define ICR_FABS fabs
#define ICR_EXP exp
#define ICR_SNAP 1e-12
#endif

#define ICR_NUH (ICNDM_RTI_NU * ICNDM_RTI_N)
#define ICR_NXH (ICNDM_RTI_NX * ICNDM_RTI_N)
#define ICR_POS(n) ((n) > 0 ? (n) : 1) /* a C array has at least one element */

#if ICNDM_RTI_DAQP
#define ICR_DQ_NU (ICR_NZ - ICR_DQ_MS)  /* DAQP's variables that H couples */
#define ICR_DQ_NG (ICR_NCON - ICR_DQ_MS) /* DAQP's general rows */
/* The DAQP adapter's state (icndm_rti_daqp.c): the QP in DAQP's variables and DAQP's own
 * workspace, whose arrays are these members (wired in icr_daqp_init; DAQP allocates
 * nothing). nz variables (ms simple bounds, whose H is diagonal, then nu coupled), nc rows. */
typedef struct {
    icr_real U[ICR_POS(ICR_DQ_NU) * ICR_POS(ICR_DQ_NU)]; /* H's coupled block, then its R
                                     (H = R'R), then R^-1: row-major upper, in place */
    icr_real rs[ICR_POS(ICR_DQ_MS)], coef[ICR_POS(ICR_DQ_MS)]; /* R, A on the simple bounds */
    icr_real q[ICR_NZ]; /* scratch of R^-1's rows, then q, then H^-1 q, in DAQP's order */
    /* DAQP's workspace arrays (the sizes of DAQP's allocate_daqp_workspace/_ldp, ns = 0) */
    icr_real M[ICR_POS(ICR_DQ_NG) * ICR_NZ], v[ICR_NZ], dupper[ICR_NCON], dlower[ICR_NCON];
    icr_real scaling[ICR_NCON];
    int sense[ICR_NCON];
    icr_real lam_w[ICR_NZ + 1], lam_star[ICR_NZ + 1], D[ICR_NZ + 1], xldl[ICR_NZ + 1],
        zldl[ICR_NZ + 1], L[(ICR_NZ + 1) * (ICR_NZ + 2) / 2], u[ICR_NZ], xold[ICR_NZ];
    int WS[ICR_NZ + 1], prox_mask[ICR_NZ];
    DAQPProblem qp;
    DAQPSettings settings;
    DAQPWorkspace work;
    int cold; /* 1: start from an empty working set */
} icr_daqp;
/* DAQP's exit flag when the iteration budget (daqp_max_iter) ran out */
#define ICR_DQ_BUDGET_SPENT (-4)
#endif

/* The runtime model monitor's state (icndm_rti_monitor.c). */
typedef struct {
    icr_real share, bias, peak; /* ModelMonitor's s, b, m */
    icr_real drift[ICNDM_RTI_NX]; /* its d: the mean signed residual of the drift rule */
    icr_real lam;               /* the peak's decay exp(-1 / (10 window)) */
    icr_real scale;             /* w_k / w of the tube in use */
    icr_real margins[ICNDM_RTI_N]; /* the tube's margins in use (A) */
    int outside, flags, samples_outside;
    int clamped; /* the monitor asks for more than the capped scale */
    icr_real rv, vv;  /* the sensor-gain estimate's averages of r . v and v . v */
    icr_real derating; /* the held 1 - g of the derate reaction */
    icr_real derate;   /* its derating of the current limit in use (A) */
    int stopped;       /* the safe reaction's stop */
} icr_monitor;

typedef struct {
    unsigned magic; /* ICR_MAGIC once initialised */
    const void *self; /* where it was initialised: a copied workspace is not (DAQP's
                       * pointers point into the original) */
    icndm_rti_settings S;
    icr_real rho0; /* OSQP's rho as generated (OSQP builds) */
    icr_real u_last[ICNDM_RTI_NU], u_applied[ICNDM_RTI_NU], y_prev[ICNDM_RTI_NX],
        w_prev[ICNDM_RTI_NE], pred_next[ICNDM_RTI_NX], dist[ICNDM_RTI_NX];
    int have_prev, have_plan, plan_pos, failures, inject;
    icr_real u_issued_radius; /* the circle u_last was issued within */
    int implausible_run, implausible_total;
    int reanchor_total; /* out-of-reach runs ended by accepting the measurement */
    /* the screen of the exogenous inputs: last plausible w, samples since, run, total */
    icr_real w_good[ICNDM_RTI_NE];
    int w_have, w_gap, w_run, w_total;
    int w_flag_prev; /* the last sample's w was screened out (its prediction not learnt from) */
    icr_real cur_shift[ICNDM_RTI_N]; /* scaled shift of the current rows' upper bounds */
    int tighten;
    icr_real plan[ICR_NUH], plan_used[ICR_NUH]; /* scratch; that of the last solved QP */
    icr_real zs[ICR_NZ], ys[ICR_NCON], xtp[ICR_NXH];
    int have_z;
    /* icr_qp's outputs and both Functions' work vectors */
    icr_real o_px[ICR_POS(ICR_NNZ_P)], o_ax[ICR_NNZ_A], o_l[ICR_NCON], o_u[ICR_NCON],
        o_q[ICR_NZ], o_zws[ICR_NZ], o_yws[ICR_NCON], o_xl[ICNDM_RTI_CONDENSED ? ICR_NXH : 1];
    icr_real o_G[ICNDM_RTI_CONDENSED ? ICR_NXH * ICR_NUH : 1],
        o_g[ICNDM_RTI_CONDENSED ? ICR_NXH : 1];
    icr_int qp_iw[ICR_POS(ICR_QP_SZ_IW)];
    icr_real qp_w[ICR_POS(ICR_QP_SZ_W)];
    icr_int f_iw[ICR_POS(ICR_F_SZ_IW)];
    icr_real f_w[ICR_POS(ICR_F_SZ_W)];
#if ICNDM_RTI_DAQP
    icr_daqp dq;
#endif
    icr_monitor mon;
} icr_state;

#define ICR_MAGIC 0x1c4d3a71u
/* initialised, and here: a workspace copied elsewhere is re-initialised, not used */
#define ICR_LIVE(st) ((st)->magic == ICR_MAGIC && (st)->self == (const void *)(st))

/* icndm_rti_data.c (generated from icndm_mpc.control.compiled.settings_table): 0, or the
 * code of the first field of s that breaks its rule. */
int icr_settings_check(const icndm_rti_settings *s);

/* icndm_rti_monitor.c: the monitor's reset (the
 * calibrated tube back in st->cur_shift); one sample: y_raw the measurement, p its prediction
 * without the disturbance (NULL: none), flagged whether y_raw was implausible, yv and w the
 * state and exogenous inputs used, v the sensor-gain secant (NULL: none), s the residual the
 * declared speed error explains (0: none; the residual is shortened by it); this sample's
 * verdict into info, and with adaptive_tightening or the derate reaction the tube's shift of
 * the current rows into st->cur_shift. */
void icr_monitor_reset(icr_state *st);
void icr_monitor_sample(icr_state *st, const icr_real *y_raw, const icr_real *p, int flagged,
                        const icr_real *yv, const icr_real *w, const icr_real *v, icr_real s,
                        icndm_rti_info *info);

#if ICNDM_RTI_DAQP
/* icndm_rti_daqp.c: wire DAQP's workspace to st->dq (no allocation); solve the QP in
 * st->o_* from the last working set: DAQP's exit flag (> 0 solved), z and the multipliers
 * (OSQP's convention) into z, y; DAQP's iterations into iters. */
void icr_daqp_init(icr_state *st);
int icr_daqp_solve(icr_state *st, icr_real *z, icr_real *y, int *iters);
#endif

#endif /* ICNDM_RTI_INTERNAL_H */
