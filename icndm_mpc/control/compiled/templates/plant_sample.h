/* plant_sample.h -- not a header of the library: the harness's plant sample, inlined at
 * @PLANT_SAMPLE@ into main.c and target_main.c when they are written (one copy of it). The
 * file around it defines plant_int, PLANT_SZ_IW, PLANT_SZ_W and OMEGA_E and declares
 * plant_F. */
/* One sample of the plant under the command u (V): the inverter's circle |u| <= u_max, the
 * one-step computation delay (pending: the command issued last sample), the motor (x, A). */
static void plant_sample(double *x, double *pending, const double *u, double u_max) {
    double v[2] = {u[0], u[1]}, uin[3], xn[2];
    plant_int piw[PLANT_SZ_IW > 0 ? PLANT_SZ_IW : 1];
    double pw[PLANT_SZ_W > 0 ? PLANT_SZ_W : 1];
    const double *parg[8];
    double *pres[8];
    double nrm = sqrt(v[0] * v[0] + v[1] * v[1]);
    if (nrm > u_max) {
        v[0] *= u_max / nrm;
        v[1] *= u_max / nrm;
    }
    uin[0] = pending[0];
    uin[1] = pending[1];
    uin[2] = OMEGA_E;
    pending[0] = v[0];
    pending[1] = v[1];
    parg[0] = x;
    parg[1] = uin;
    pres[0] = xn;
    plant_F(parg, pres, piw, pw, 0);
    x[0] = xn[0];
    x[1] = xn[1];
}
