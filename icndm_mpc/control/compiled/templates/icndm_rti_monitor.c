/*
 * icndm_rti_monitor.c -- the runtime model monitor of the compiled RTI (template of
 * icndm_mpc.control.compiled; read icndm_rti.h, ICNDM_RTI_MSG_OUTSIDE_ENVELOPE).
 *
 * The rules of icndm_mpc.control.monitor.ModelMonitor (update, w_scale) and of
 * MPCBase._monitor (the adaptive tube: recomputed on a 5 % change of w_k / w, the largest
 * scale that keeps 10 % of the last stage's noise-only limit where the tube would reach the
 * limit), sample for sample and in the same order of operations, so that the statistics
 * agree with the Python MPCs' to rounding. Its state is st->mon (icndm_rti_internal.h).
 */
#include <limits.h>
#include <math.h>
#include <string.h>

#include "icndm_rti_internal.h"

extern const icr_real icr_Ec_cur[ICNDM_RTI_N]; /* Ruiz scaling of the current-limit rows */

#define NX ICNDM_RTI_NX
#define NE ICNDM_RTI_NE
#define N ICNDM_RTI_N

/* The tube of scale s, lowered by the derating st->mon.derate, into st->cur_shift and
 * st->mon.margins: at 1 and no derating the calibrated tube of current_tightening (as
 * icndm_rti_init sets it), else E_k (1 - ((I_MAX - c_k) / I_MAX)^2), c_k = c0_k + s cw_k +
 * derate (the Python RTI's shift of current_tube(..., w_scale=s) and MPCBase._derate_tube). */
static void apply_scale(icr_state *st, icr_real s) {
    const icndm_rti_settings *S = &st->S;
    const icr_real dr = st->mon.derate;
    int k, any = 0;
    st->mon.scale = s;
    for (k = 0; k < N; ++k) {
        icr_real c = S->tube_margin0[k] + s * S->tube_margin_w[k] + dr;
        icr_real lim = (ICNDM_RTI_I_MAX - c) / ICNDM_RTI_I_MAX;
        st->mon.margins[k] = c;
        st->cur_shift[k] = s == 1.0 && dr == 0.0 ? icr_Ec_cur[k] * S->current_tightening[k]
                                                 : icr_Ec_cur[k] * (1.0 - lim * lim);
        if (S->current_tightening[k] != 0.0) any = 1;
    }
    st->tighten = any || s != 1.0 || dr != 0.0;
}

void icr_monitor_reset(icr_state *st) {
    icr_monitor *m = &st->mon;
    m->share = m->bias = m->peak = 0.0;
    memset(m->drift, 0, sizeof m->drift);
    m->outside = m->flags = m->samples_outside = m->clamped = m->stopped = 0;
    m->rv = m->vv = m->derating = m->derate = 0.0;
    m->lam = st->S.model_monitor ? ICR_EXP(-1.0 / (10.0 * st->S.monitor_window)) : 0.0;
    apply_scale(st, 1.0);
}

/* ModelMonitor.w_scale: w_k / w while outside the envelope, else 1. */
static icr_real wanted_scale(const icr_state *st) {
    icr_real r;
    if (!st->mon.outside || st->S.monitor_w <= 0.0) return 1.0;
    r = st->mon.peak / st->S.monitor_w;
    return r > 1.0 ? r : 1.0;
}

/* MPCBase._monitor's adaptive tube: the scale for `want`, the monitor's w_k / w, capped at the
 * one that keeps 10 % of the last stage's noise-only limit, max(1, 0.9 (I_MAX - c0) / cw)
 * (MPCBase._scale_cap; a NaN gives 1): a larger peak never gives a looser tube. */
static void adapt(icr_state *st, icr_real want) {
    icr_real s = want, cur = st->mon.scale;
    const icr_real c0 = st->S.tube_margin0[N - 1], cw = st->S.tube_margin_w[N - 1];
    st->mon.clamped = 0;
    if (cw > 0.0) {
        icr_real cap = 0.9 * (ICNDM_RTI_I_MAX - c0) / cw;
        if (!(cap > 1.0)) cap = 1.0;
        st->mon.clamped = want > cap;
        if (st->mon.clamped) s = cap;
    }
    if (!(ICR_FABS(s - cur) > 0.05 * cur || (s == 1.0 && cur != 1.0))) return;
    apply_scale(st, s);
}

/* The derate reaction (ModelMonitor.derate, MPCBase._derate_tube): (1 - g) I_MAX, held, at
 * most 90 % of the last stage's limit without it; the tube moved where it changed or the
 * scale did (rescaled: moved). */
static void derate(icr_state *st, int rescaled) {
    icr_monitor *m = &st->mon;
    icr_real c_last = m->margins[N - 1] - m->derate, cap, d;
    cap = 0.9 * (ICNDM_RTI_I_MAX - c_last);
    d = m->derating * ICNDM_RTI_I_MAX;
    if (d > cap) d = cap;
    if (d == m->derate && !rescaled) return;
    m->derate = d;
    apply_scale(st, m->scale);
}

/* ModelMonitor.gain: 1 + E[r . v] / E[v . v] (1 before any excitation). */
static icr_real gain(const icr_monitor *m) { return m->vv > 0.0 ? 1.0 + m->rv / m->vv : 1.0; }

void icr_monitor_sample(icr_state *st, const icr_real *y_raw, const icr_real *p, int flagged,
                        const icr_real *yv, const icr_real *w, const icr_real *v, icr_real s,
                        icndm_rti_info *info) {
    const icndm_rti_settings *S = &st->S;
    icr_monitor *m = &st->mon;
    icr_real a, r = 0.0, nu2, want, scale0 = m->scale, dd = 0.0, drift_thr, bias_thr, f = 1.0;
    icr_real e[NX];
    int i, off = 0, have_r = p && !flagged;
    info->monitor_flags = 0;
    info->have_residual = 0;
    info->monitor_residual = 0.0;
    info->tube_w = S->monitor_w * m->scale;
    info->derate = m->derate;
    info->sensor_gain = 1.0;
    info->safe_stop = m->stopped;
    if (!S->model_monitor) {
        info->monitor_share = info->monitor_bias = info->monitor_drift = 0.0;
        return;
    }
    a = 1.0 / (icr_real)S->monitor_window;
    nu2 = 2 * S->monitor_noise;
    if (have_r) {
        icr_real ee = 0.0;
        for (i = 0; i < NX; ++i) ee += (y_raw[i] - p[i]) * (y_raw[i] - p[i]);
        r = ICR_SQRT(ee);
        /* MPCBase._speed_allowed: shortened by what the declared speed error explains */
        if (s > 0.0 && isfinite(r)) f = r > s ? (r - s) / r : 0.0;
        for (i = 0; i < NX; ++i) e[i] = (y_raw[i] - p[i]) * f;
        if (s > 0.0) {
            ee = 0.0;
            for (i = 0; i < NX; ++i) ee += e[i] * e[i];
            r = ICR_SQRT(ee);
        }
        info->have_residual = 1;
        info->monitor_residual = r;
    }
    if (have_r && isfinite(r)) {
        icr_real decayed = m->lam * m->peak;
        m->share = (1 - a) * m->share + a * (r > S->monitor_w + nu2 ? 1.0 : 0.0);
        m->peak = r - nu2 >= decayed ? r - nu2 : decayed;
        m->bias = (1 - a) * m->bias + a * r;
        {
            /* ModelMonitor's drift rule: the signed residual averaged over drift_windows */
            icr_real ad = a / (icr_real)S->monitor_drift_windows;
            for (i = 0; i < NX; ++i) m->drift[i] = (1 - ad) * m->drift[i] + ad * e[i];
        }
        if (v) {
            icr_real rv = 0.0, vv = 0.0;
            for (i = 0; i < NX; ++i) {
                rv += (y_raw[i] - p[i]) * v[i];
                vv += v[i] * v[i];
            }
            if (isfinite(rv) && isfinite(vv)) {
                m->rv = (1 - a) * m->rv + a * rv;
                m->vv = (1 - a) * m->vv + a * vv;
            }
        }
    }
    for (i = 0; i < NX; ++i) dd += m->drift[i] * m->drift[i];
    dd = ICR_SQRT(dd);
    drift_thr = S->monitor_drift_level +
                4.0 * S->monitor_noise / ((icr_real)S->monitor_drift_windows * S->monitor_window);
    bias_thr = S->monitor_bias_factor * S->monitor_rms + nu2;
    m->outside = m->share > S->monitor_alarm ||
                 (S->monitor_rms > 0.0 && m->bias > bias_thr) ||
                 (S->monitor_rms > 0.0 && dd > drift_thr);
    if (m->outside && m->samples_outside < INT_MAX) ++m->samples_outside; /* saturates */
    if (S->monitor_reaction == 2 && m->outside) m->stopped = 1;
    if (S->monitor_reaction == 1) {
        icr_real lack = 1.0 - gain(m);
        const icr_real rel = ICNDM_RTI_DERATE_RELEASE;
        if (m->outside)
            m->derating = lack > m->derating ? lack : m->derating;
        else if (m->share <= rel * S->monitor_alarm &&
                 (S->monitor_rms <= 0.0 || (m->bias <= rel * bias_thr && dd <= rel * drift_thr)))
            m->derating = 0.0; /* released: every statistic below its share of the threshold */
    }
    if (S->monitor_region) {
        for (i = 0; i < NX; ++i)
            if (yv[i] < S->region_x_low[i] || yv[i] > S->region_x_high[i]) off = 1;
        for (i = 0; i < NE; ++i)
            if (w[i] < S->region_w_low[i] || w[i] > S->region_w_high[i]) off = 1;
    }
    m->flags = (m->outside ? ICNDM_RTI_MSG_OUTSIDE_ENVELOPE : 0) |
               (off ? ICNDM_RTI_MSG_OUTSIDE_DATA : 0);
    if (S->adaptive_tightening) {
        want = wanted_scale(st);
        adapt(st, want);
        /* the monitor asks for more than the cap: the tube is held short of the limit */
        if (m->clamped) m->flags |= ICNDM_RTI_MSG_TUBE_AT_LIMIT;
    }
    if (S->monitor_reaction == 1) {
        derate(st, m->scale != scale0);
        info->sensor_gain = gain(m);
    }
    info->derate = m->derate;
    info->safe_stop = m->stopped;
    info->monitor_flags = m->flags;
    info->monitor_share = m->share;
    info->monitor_bias = m->bias;
    info->monitor_drift = dd;
    info->tube_w = S->monitor_w * m->scale;
}

int icndm_rti_monitor(const icndm_rti_workspace *ws, icndm_rti_monitor_stats *out) {
    const icr_state *st = (const icr_state *)ws;
    if (!ws || !out || !ICR_LIVE(st)) return ICNDM_RTI_BAD_SETTINGS;
    out->active = st->S.model_monitor != 0;
    out->adaptive = st->S.model_monitor && st->S.adaptive_tightening;
    out->flags = st->mon.flags;
    out->samples_outside = st->mon.samples_outside;
    out->share = st->mon.share;
    out->bias = st->mon.bias;
    {
        icr_real dd = 0.0;
        for (int i = 0; i < NX; ++i) dd += st->mon.drift[i] * st->mon.drift[i];
        out->drift = ICR_SQRT(dd);
    }
    out->peak = st->mon.peak;
    out->w_scale = st->mon.scale;
    out->tube_w = st->S.monitor_w * st->mon.scale;
    memcpy(out->margins, st->mon.margins, sizeof out->margins);
    return ICNDM_RTI_OK;
}
