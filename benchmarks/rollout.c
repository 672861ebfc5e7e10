/* The benchmarked closed loop as a scalar compiled loop: fixed-step RK4, one thread.
 *
 * smc-bs (tanh switching, link measurement) on the elastic plant (smooth Stribeck
 * friction) along a quintic reference; IAE and ISV integrated as four extra states.
 * Written from shared/spec/MODEL.md, the same equations as benchmarks/reference_model.py.
 * State: q_a1 q_a2 x y dq_a1 dq_a2 dx dy IAE_x IAE_y ISV_1 ISV_2.
 *
 * Built and run by benchmarks/baselines.py (gcc -O3, no other flags). Input on stdin, one number
 * per token:  plant parameters (NP of them, in the order of PNAMES below), the
 * controller's nominal m m1 m2 ms1 ms2 J1 J2 g a, the gains k[2] beta[2] gamma[2] eps[2],
 * the reference P0[2] P1[2] move_time, horizon, dt, the 8-number initial state, and the
 * number of repetitions.  Output: the criteria of the run, its end time and failure flag,
 * and the best and median wall time of one rollout over the repetitions.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

enum { A, M, M1, M2, MS1, MS2, J1, J2, G, MA, B, KT, BT, GFS, GFC, VS, VEPS, YMIN, YMARGIN, STROKE, NP };

typedef struct {
    double pl[NP];      /* plant parameters */
    double nm[9];       /* nominal model: m m1 m2 ms1 ms2 J1 J2 g a */
    double k[2], beta[2], gamma[2], eps[2];
    double P0[2], P1[2], tm;
} Problem;

/* M (row-major m11 m12 m21 m22) and N of MODEL.md with masses m, m1, m2. */
static inline void model_terms(double a, double ms1, double ms2, double jt, double g,
                               double m, double m1, double m2, double y, double dy,
                               double Mo[4], double No[2]) {
    double lam1 = ms1 / a, lam2 = ms2 / a;
    double C = sqrt(a * a - y * y);
    double k1 = 2.0 * m1 - 3.0 * lam1 - lam2;
    double k2 = 2.0 * m2 - 3.0 * lam2 - lam1;
    double mc2 = m * C * C + jt;
    double inv2cy = 1.0 / (2.0 * C * y);
    Mo[0] = m1 + 0.5 * (m - lam1 + lam2);
    Mo[1] = (k1 * y * y + mc2) * inv2cy;
    Mo[2] = m2 + 0.5 * (m - lam2 + lam1);
    Mo[3] = -(k2 * y * y + mc2) * inv2cy;
    double p = (m + lam1 + lam2) * g * C / (2.0 * y);
    double v = dy * dy / (2.0 * C * C * C);
    No[0] = (k1 * a * a + jt) * v + p;
    No[1] = -(k2 * a * a + jt) * v - p;
}

static inline void rhs(const Problem *pb, double t, const double *z, double *dz) {
    const double *pl = pb->pl, *nm = pb->nm;
    /* reference */
    double tau = t / pb->tm;
    tau = tau < 0.0 ? 0.0 : (tau > 1.0 ? 1.0 : tau);
    double s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau));
    double ds = 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau) / pb->tm;
    double dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / (pb->tm * pb->tm);
    double Pd[2], dPd[2], ddPd[2];
    for (int i = 0; i < 2; i++) {
        double d = pb->P1[i] - pb->P0[i];
        Pd[i] = pb->P0[i] + d * s; dPd[i] = d * ds; ddPd[i] = d * dds;
    }
    const double *qa = z, *P = z + 2, *dqa = z + 4, *dP = z + 6;
    /* controller (nominal model, link measurement) */
    double psi[2];
    for (int i = 0; i < 2; i++) {
        double e = P[i] - Pd[i], de = dP[i] - dPd[i];
        double S = de + pb->k[i] * e;
        psi[i] = ddPd[i] - pb->k[i] * de - e - pb->gamma[i] * tanh(S / pb->eps[i]) - pb->beta[i] * S;
    }
    double Mn[4], Nn[2];
    model_terms(nm[8], nm[3], nm[4], nm[5] + nm[6], nm[7], nm[0], nm[1], nm[2], P[1], dP[1], Mn, Nn);
    double F[2] = {Mn[0] * psi[0] + Mn[1] * psi[1] + Nn[0], Mn[2] * psi[0] + Mn[3] * psi[1] + Nn[1]};
    /* plant */
    double a = pl[A];
    double C = sqrt(a * a - P[1] * P[1]);
    double r = P[1] / C;
    double q[2] = {P[0] - C, P[0] + C};
    double dq[2] = {dP[0] + r * dP[1], dP[0] - r * dP[1]};
    double gt[2];
    for (int i = 0; i < 2; i++) {
        gt[i] = pl[KT] * (qa[i] - q[i]) + pl[BT] * (dqa[i] - dq[i]);
        double applied = F[i] - pl[B] * dqa[i] - gt[i];
        double w = dqa[i] / pl[VS];
        double gf = (pl[GFC] + (pl[GFS] - pl[GFC]) * exp(-w * w)) * tanh(dqa[i] / pl[VEPS]);
        dz[i] = dqa[i];
        dz[4 + i] = (applied - gf) / pl[MA];
    }
    double Ml[4], Nl[2];
    model_terms(a, pl[MS1], pl[MS2], pl[J1] + pl[J2], pl[G], pl[M], pl[M1] - pl[MA], pl[M2] - pl[MA],
                P[1], dP[1], Ml, Nl);
    double r0 = gt[0] - Nl[0], r1 = gt[1] - Nl[1];
    double det = Ml[0] * Ml[3] - Ml[1] * Ml[2];
    dz[2] = dP[0]; dz[3] = dP[1];
    dz[6] = (Ml[3] * r0 - Ml[1] * r1) / det;
    dz[7] = (Ml[0] * r1 - Ml[2] * r0) / det;
    dz[8] = fabs(Pd[0] - P[0]); dz[9] = fabs(Pd[1] - P[1]);
    dz[10] = F[0] * F[0]; dz[11] = F[1] * F[1];
}

static int flags(const Problem *pb, const double *z) {
    const double *pl = pb->pl;
    int f = 0;
    double y = z[3];
    if (!(y > pl[YMIN])) f |= 1;
    if (!(y < pl[A] - pl[YMARGIN])) f |= 2;
    if (fabs(z[0]) > pl[STROKE] || fabs(z[1]) > pl[STROKE]) f |= 4;
    for (int i = 0; i < 8; i++) if (!isfinite(z[i])) f |= 8;
    return f;
}

/* One rollout; returns the failure flag, writes the final state and the end time. */
__attribute__((noinline)) static int rollout(const Problem *pb, const double *x0, double T, double dt,
                                             double *z, double *t_end) {
    double k1[12], k2[12], k3[12], k4[12], w[12];
    memcpy(z, x0, 8 * sizeof(double));
    for (int i = 8; i < 12; i++) z[i] = 0.0;
    long n = lround(T / dt);
    double h = T / (double)n;
    for (long s = 0; s < n; s++) {
        double t = s * h;
        rhs(pb, t, z, k1);
        for (int i = 0; i < 12; i++) w[i] = z[i] + 0.5 * h * k1[i];
        rhs(pb, t + 0.5 * h, w, k2);
        for (int i = 0; i < 12; i++) w[i] = z[i] + 0.5 * h * k2[i];
        rhs(pb, t + 0.5 * h, w, k3);
        for (int i = 0; i < 12; i++) w[i] = z[i] + h * k3[i];
        rhs(pb, t + h, w, k4);
        for (int i = 0; i < 12; i++) z[i] += h / 6.0 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
        int f = flags(pb, z);
        if (f) { *t_end = t + h; return f; }
    }
    *t_end = T;
    return 0;
}

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double rd(void) {
    double v;
    if (scanf("%lf", &v) != 1) { fprintf(stderr, "rollout.c: bad input\n"); exit(2); }
    return v;
}

int main(void) {
    Problem pb;
    for (int i = 0; i < NP; i++) pb.pl[i] = rd();
    for (int i = 0; i < 9; i++) pb.nm[i] = rd();
    for (int i = 0; i < 2; i++) pb.k[i] = rd();
    for (int i = 0; i < 2; i++) pb.beta[i] = rd();
    for (int i = 0; i < 2; i++) pb.gamma[i] = rd();
    for (int i = 0; i < 2; i++) pb.eps[i] = rd();
    pb.P0[0] = rd(); pb.P0[1] = rd(); pb.P1[0] = rd(); pb.P1[1] = rd(); pb.tm = rd();
    double T = rd(), dt = rd();
    double x0[8];
    for (int i = 0; i < 8; i++) x0[i] = rd();
    int reps = (int)rd();
    if (reps < 1) reps = 1;
    double *times = malloc(reps * sizeof(double));
    double z[12], t_end = 0.0;
    int f = 0;
    volatile double sink = 0.0;
    for (int r = 0; r < reps; r++) {
        double t0 = now();
        f = rollout(&pb, x0, T, dt, z, &t_end);
        times[r] = now() - t0;
        sink += z[8];
    }
    qsort(times, reps, sizeof(double), cmp);
    printf("iae %.17g %.17g\nisv %.17g %.17g\nt_end %.17g\nfailure %d\n", z[8], z[9], z[10], z[11], t_end, f);
    printf("best_s %.9g\nmedian_s %.9g\nsteps %ld\n", times[0], times[reps / 2], lround(T / dt));
    free(times);
    return sink == 12345.6789;
}
