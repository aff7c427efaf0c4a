/* _polish_core.h: the scalar core of lurie-cert's network evaluation, in C99.
 *
 * Shared by the batch kernel (_kernel.c, SIMD lanes over states) and the C
 * export (lurie_net.c, one state per call): the thresholds, the duality-gap
 * certificate of a point (lc_certify, as lurie_cert.polish.Polisher.certify),
 * the verified polish (lc_polish, as Polisher.polish with singular="fail"),
 * and a one-state evaluation (lc_eval_one, as the numpy backend of
 * lurie_cert.fasteval).  No dynamic memory.  Work arrays are declared with
 * LC_WORK (and the one units x units matrix with LC_WORK_MAT): in the batch
 * kernel they are variable-length arrays sized by the problem; the C export
 * defines LC_STATIC_WORK and the capacities LC_P (units), LC_N (states),
 * LC_NU (decision variables), LC_M1 (max(inputs, 1)) and LC_CW (cache key
 * words), and every work array is then a static array of its capacity: no
 * variable-length array, a stack frame that does not grow with the problem,
 * and a workspace whose size is known at compile time (not reentrant).  The
 * two Cholesky factors (the polish solve's and the KKT certificate's) share
 * one static matrix: the solve's is dead once its point is certified.
 */
#ifndef LURIE_POLISH_CORE_H
#define LURIE_POLISH_CORE_H
#include <math.h>
#include <stdint.h>
#include <stddef.h>

/* The one definition of the kernel's ABI: bump it whenever lc_dims, lc_weights or an entry
 * point changes (lurie_cert/_kernel_build.py reads it; the loader refuses a kernel built for another). */
#define LC_ABI_VERSION 6

/* LC_POLISH 0 compiles the layers, the Lipschitz exit and the a priori bound only
 * (the C export's layers-only form, which carries no polish data). */
#ifndef LC_POLISH
#define LC_POLISH 1
#endif

#ifdef LC_STATIC_WORK
#define LC_WORK(type, name, count, cap) static type name[cap]
#if LC_POLISH
static double lc_work_mat[LC_P * LC_P];
#endif
#define LC_WORK_MAT(name, count) double *const name = lc_work_mat
#else
#define LC_WORK(type, name, count, cap) type name[count]
#define LC_WORK_MAT(name, count) double name[count]
#endif

typedef struct {
    int64_t N;        /* states */
    int n, p, m, nu, ng;  /* state dim, units, inputs, decision variables, general units */
    int depth, early, kzero, const_thr, certified;
    int pfirst, pevery, psteps;  /* polish schedule; psteps = 0: no polish */
    double factor;    /* c rate / (1 - rate) (0 if not certified) */
    double factor1;   /* c / (1 - rate), float-mode honest bound */
    double tol, eb;   /* tolerance, a priori error bound at depth (inf if none) */
    double cheap;     /* exit impossible while ||d||_2^2 > cheap */
    double inv_sqrt_lam, h_first, gamma, nH, nF, nG, tri_fac;  /* polish certificate constants */
    double dM, lam_max_M;  /* KKT certificate: |(I - D) - g H^-1 g'|, an upper bound on lambda_max */
    int cwords, csize, cper;  /* cache: uint64 words per key, hash table size (0: none), sets per bucket */
} lc_dims;

typedef struct {  /* weights: layer matrices in row form (p x p etc.), polish data row-major */
    const void *A1, *B1, *C1, *c0, *L;          /* REAL */
    const double *lo0, *lox, *hi0, *hix;        /* thresholds: p, p x n */
    const double *Yf, *WfT;                     /* nu x n, p x nu */
    const double *A1d, *B1d, *C1d, *c0d, *Rd;   /* double (float-mode bound) */
    const double *M, *D, *Zx, *z0;              /* p x p, p x p, p x n, p */
    const double *H, *F, *g, *gnorm;            /* nu x nu, nu x n, p x nu, p */
    const double *loxa, *hixa;                  /* |lox|, |hix|: p x n */
    const int32_t *var, *gen, *has_lower;       /* p, ng, p */
    const double *snap_hi, *snap_lo, *var_lo, *var_hi;  /* p */
    const double *first_lo, *first_hi;          /* m */
    const double *Ld;                           /* Cholesky factor of P (row form, double) */
    const double *LH;                           /* Cholesky factor of H, lower, row-major (nu x nu) */
    const double *sqrt_Mii;                     /* sqrt(M_ii + dM): |g_i e| <= sqrt_Mii ||e||_H */
    /* active-set cache (lurie_cert.polish.ActiveSetCache.c_tables) */
    const uint64_t *ckeys;                      /* packed bucket keys, cwords each */
    const int32_t *ctable, *clists;             /* FNV-1a open addressing -> bucket; its sets (cper, -1 pad) */
    const int8_t *csets;                        /* set patterns, p each */
    const int64_t *claw_off;                    /* per set: v*(x) law (p x (n+1)) then sigma_A law (k x (n+1)) */
    const double *claw;
    const int64_t *ccert_off;                   /* per set: its law certificate (ActiveSetCache.c_tables) */
    const double *ccert;
} lc_weights;

/* Thresholds of one state, in double (infinite ones stay infinite). */
static void lc_thr(const lc_weights *w, int n, int p, const double *x, double *lo, double *hi)
{
    for (int i = 0; i < p; i++) {
        double a = w->lo0[i], b = w->hi0[i];
        if (!isinf(a)) for (int k = 0; k < n; k++) a += x[k] * w->lox[i * n + k];
        if (!isinf(b)) for (int k = 0; k < n; k++) b += x[k] * w->hix[i * n + k];
        lo[i] = a;
        hi[i] = b;
    }
}

#if LC_POLISH
static double lc_norm(const double *a, int k)
{
    double s = 0;
    for (int i = 0; i < k; i++) s += a[i] * a[i];
    return sqrt(s);
}

/* The bucket of pattern pat (-1 if none). */
static int lc_cache_bucket(const lc_dims *d, const lc_weights *w, const int8_t *pat)
{
    if (d->csize <= 0) return -1;
    const int W = d->cwords, p = d->p;
    LC_WORK(uint64_t, key, W, LC_CW);
    for (int q = 0; q < W; q++) key[q] = 0;
    for (int i = 0; i < p; i++) {
        if (pat[i] > 0) key[(2 * i) / 64] |= (uint64_t)1 << ((2 * i) % 64);
        else if (pat[i] < 0) key[(2 * i + 1) / 64] |= (uint64_t)1 << ((2 * i + 1) % 64);
    }
    uint64_t h = 14695981039346656037ULL;
    for (int q = 0; q < W; q++) h = (h ^ key[q]) * 1099511628211ULL;
    for (uint64_t slot = h & (uint64_t)(d->csize - 1);; slot = (slot + 1) & (uint64_t)(d->csize - 1)) {
        const int32_t j = w->ctable[slot];
        if (j < 0) return -1;
        const uint64_t *kj = w->ckeys + (size_t)j * W;
        int same = 1;
        for (int q = 0; q < W && same; q++) same = (kj[q] == key[q]);
        if (same) return j;
    }
}

/* The cached set whose region holds x, tried in the bucket's order, as
 * ActiveSetCache.locate: writes sigma (dense, p) and returns 1 if found. */
static int lc_cache_locate(const lc_dims *d, const lc_weights *w, const double *x, const int8_t *pat,
                           const double *lo, const double *hi, double *sig)
{
    const int b = lc_cache_bucket(d, w, pat);
    if (b < 0) return 0;
    const int p = d->p, n = d->n, n1 = n + 1;
    for (int c = 0; c < d->cper; c++) {
        const int s = w->clists[(size_t)b * d->cper + c];
        if (s < 0) return 0;
        const int8_t *sp = w->csets + (size_t)s * p;
        const double *V = w->claw + w->claw_off[s];
        int in = 1;
        for (int i = 0; i < p && in; i++) {
            double v = V[i * n1 + n];
            for (int k = 0; k < n; k++) v += V[i * n1 + k] * x[k];
            in = ((int8_t)((v > hi[i]) - (v < lo[i])) == sp[i]);
        }
        if (!in) continue;
        const double *E = V + (size_t)p * n1;
        int a = 0;
        for (int i = 0; i < p; i++) {
            sig[i] = 0;
            if (!sp[i]) continue;
            double v = E[a * n1 + n];
            for (int k = 0; k < n; k++) v += E[a * n1 + k] * x[k];
            sig[i] = v;
            a++;
        }
        return 1;
    }
    return 0;
}

/* The law certificate of the cached sets of x's bucket, in the bucket's order, as
 * ActiveSetCache.certify_laws (lurie_cert.polish.law_certificate): the set's affine laws at
 * x and margins linear in |x|, no solve.  Returns 1 and writes ufirst (clipped), *bound
 * for the first set certified within tol. */
static int lc_cache_law(const lc_dims *d, const lc_weights *w, const double *x, const int8_t *pat,
                        double *ufirst, double *bound)
{
    const int b = lc_cache_bucket(d, w, pat);
    if (b < 0) return 0;
    const int p = d->p, n = d->n, m = d->m, n1 = n + 1;
    double xn = 0, xi = 0;
    for (int k = 0; k < n; k++) {
        xn += x[k] * x[k];
        const double a = fabs(x[k]);
        xi = a > xi ? a : xi;
    }
    xn = sqrt(xn) * (1 + 1e-12);
    for (int c = 0; c < d->cper; c++) {
        const int s = w->clists[(size_t)b * d->cper + c];
        if (s < 0) return 0;
        const double *C = w->ccert + w->ccert_off[s];
        if (!(C[2] < INFINITY)) continue;  /* no law certificate for this set */
        const int q = (int)C[0], k = (int)C[1];
        const double e_sig = C[2] * xn + C[3], e_u = C[4] * xn + C[5];
        const double *Uf = C + 6, *ufc = Uf + (size_t)m * n1, *E = ufc + 2 * m;
        const double *ac = E + (size_t)k * n1, *Sr = ac + 2 * k;
        const int8_t *sp = w->csets + (size_t)s * p;
        int ok = 1;
        for (int i = 0, a = 0; i < p && ok; i++) {
            if (!sp[i]) continue;
            double v = E[a * n1 + n];
            for (int t = 0; t < n; t++) v += E[a * n1 + t] * x[t];
            ok = ((double)sp[i] * v - (ac[2 * a] * xi + ac[2 * a + 1]) > e_sig);
            a++;
        }
        for (int r = 0; r < q && ok; r++) {
            const double *row = Sr + (size_t)r * (n1 + 3);
            double v = row[n];
            for (int t = 0; t < n; t++) v += row[t] * x[t];
            ok = (v - (row[n1] * xi + row[n1 + 1]) > e_u * row[n1 + 2]);
        }
        if (!ok) continue;
        double dmax = 0;
        for (int j = 0; j < m; j++) {
            const double dj = ufc[2 * j] * xi + ufc[2 * j + 1];
            dmax = dj > dmax ? dj : dmax;
        }
        const double bb = (e_u * d->h_first + dmax) * (1 + 1e-12);
        if (!(bb <= d->tol)) continue;
        for (int j = 0; j < m; j++) {
            double v = Uf[j * n1 + n];
            for (int t = 0; t < n; t++) v += Uf[j * n1 + t] * x[t];
            v = v < w->first_lo[j] ? w->first_lo[j] : v;
            ufirst[j] = v > w->first_hi[j] ? w->first_hi[j] : v;
        }
        *bound = bb;
        return 1;
    }
    return 0;
}

/* Duality-gap certificate of the point that unit activations sig (dense, p)
 * encode, as Polisher.certify: returns the bound on |u_0 - u*_0|_inf (INFINITY
 * if the point is infeasible or a multiplier has the wrong sign) and writes
 * the (projected) first move to ufirst. */
static double lc_certify_kkt(const lc_dims *d, const lc_weights *w, const double *x, const double *sig,
                             const int8_t *pat, const double *lo, const double *hi, const double *u,
                             double rho_u, double un);

static double lc_certify(const lc_dims *d, const lc_weights *w, const double *x, const double *sig,
                         const int8_t *pat, const double *lo, const double *hi, double *ufirst)
{
    const int n = d->n, p = d->p, nu = d->nu, m = d->m;
    LC_WORK(double, u, nu, LC_NU);
    LC_WORK(double, r, nu, LC_NU);
    int bad = 0;
    for (int k = 0; k < nu; k++) {
        double a = 0;
        for (int i = 0; i < n; i++) a += w->Yf[k * n + i] * x[i];
        u[k] = a;
    }
    for (int i = 0; i < p; i++) {
        if (sig[i] == 0) continue;
        const double si = sig[i], *row = w->WfT + (size_t)i * nu;
        for (int k = 0; k < nu; k++) u[k] += si * row[k];
        if (si < 0 && !w->has_lower[i]) bad = 1;
    }
    for (int i = 0; i < p; i++) {   /* exact units: snap or clip */
        const int k = w->var[i];
        if (k < 0) continue;
        if (sig[i] > 0) u[k] = w->snap_hi[i];
        else if (sig[i] < 0) u[k] = w->snap_lo[i];
        else u[k] = u[k] < w->var_lo[i] ? w->var_lo[i] : (u[k] > w->var_hi[i] ? w->var_hi[i] : u[k]);
    }
    for (int k = 0; k < m; k++) {
        double v = u[k];
        v = v < w->first_lo[k] ? w->first_lo[k] : v;
        ufirst[k] = v > w->first_hi[k] ? w->first_hi[k] : v;
    }
    if (bad) return INFINITY;  /* a wrong sign: the KKT certificate would fail too */
    const double un = lc_norm(u, nu), xn = lc_norm(x, n), gamma = d->gamma;
    double comp = 0;
    LC_WORK(double, ax, n, LC_N);
    for (int i = 0; i < n; i++) ax[i] = fabs(x[i]);
    for (int q = 0; q < d->ng; q++) {   /* general units: slack with its rounding */
        const int i = w->gen[q];
        const double *gi = w->g + (size_t)i * nu;
        double gu = 0, err = w->gnorm[i] * un;
        for (int k = 0; k < nu; k++) gu += gi[k] * u[k];
        if (isfinite(hi[i])) {
            double t = fabs(hi[i]);
            for (int k = 0; k < n; k++) t += ax[k] * w->hixa[i * n + k];
            err += t;
        }
        if (isfinite(lo[i])) {
            double t = fabs(lo[i]);
            for (int k = 0; k < n; k++) t += ax[k] * w->loxa[i * n + k];
            err += t;
        }
        err *= gamma;
        const double su = hi[i] - gu, sl = gu - lo[i];
        if (!(su - err >= 0) || !(sl - err >= 0)) bad = 1;  /* feasibility proven, rounding included */
        if (sig[i] > 0) comp += sig[i] * ((su > 0 ? su : 0) + err);
        else if (sig[i] < 0) comp += -sig[i] * ((sl > 0 ? sl : 0) + err);
    }
    double sn = 0;
    for (int k = 0; k < nu; k++) {   /* r = H u + F x + g' sig */
        double a = 0;
        const double *hk = w->H + (size_t)k * nu;
        for (int l = 0; l < nu; l++) a += hk[l] * u[l];
        for (int i = 0; i < n; i++) a += w->F[k * n + i] * x[i];
        r[k] = a;
    }
    for (int i = 0; i < p; i++) {
        if (sig[i] == 0) continue;
        const double si = sig[i], *gi = w->g + (size_t)i * nu;
        for (int k = 0; k < nu; k++) r[k] += si * gi[k];
        sn += si * si;
    }
    const double rerr = gamma * (d->nH * un + d->nF * xn + d->nG * sqrt(sn));
    double yy = 0;
    for (int k = 0; k < nu; k++) {   /* y = L^-1 r (forward substitution), ||y|| = ||r||_{H^-1} */
        const double *lk = w->LH + (size_t)k * nu;
        double a = r[k];
        for (int l = 0; l < k; l++) a -= lk[l] * r[l];
        r[k] = a / lk[k];
        yy += r[k] * r[k];
    }
    const double rho_u = sqrt(yy) * d->tri_fac + rerr * d->inv_sqrt_lam;
    const double eH = (rho_u + sqrt(2.0 * (comp > 0 ? comp : 0))) * (1 + 1e-12);
    double b = bad ? INFINITY : eH * d->h_first;
    if (!(b <= d->tol)) {
        const double bk = lc_certify_kkt(d, w, x, sig, pat, lo, hi, u, rho_u, un);
        if (bk < b) b = bk;
    }
    return b;
}

/* The KKT certificate of an active set, as Polisher.certify_kkt: a bound linear in the
 * residuals of the point u (snapped), or INFINITY. pat: the active set (NULL: the signs of sig). */
static double lc_certify_kkt(const lc_dims *d, const lc_weights *w, const double *x, const double *sig,
                             const int8_t *pat, const double *lo, const double *hi, const double *u,
                             double rho_u, double un)
{
    const int n = d->n, p = d->p, nu = d->nu;
    const double gamma = d->gamma;
    int k = 0;
    LC_WORK(int, A, p, LC_P);
    LC_WORK(int8_t, pt, p, LC_P);
    LC_WORK(double, gu, p, LC_P);
    LC_WORK(double, err, p, LC_P);
    LC_WORK(double, ax, n, LC_N);
    for (int i = 0; i < n; i++) ax[i] = fabs(x[i]);
    for (int i = 0; i < p; i++) {
        pt[i] = pat ? pat[i] : (int8_t)((sig[i] > 0) - (sig[i] < 0));
        if (pt[i]) A[k++] = i;
        const double *gi = w->g + (size_t)i * nu;
        double a = 0, e = w->gnorm[i] * un;
        for (int l = 0; l < nu; l++) a += gi[l] * u[l];
        if (isfinite(hi[i])) {
            double t = fabs(hi[i]);
            for (int q = 0; q < n; q++) t += ax[q] * w->hixa[i * n + q];
            e += t;
        }
        if (isfinite(lo[i])) {
            double t = fabs(lo[i]);
            for (int q = 0; q < n; q++) t += ax[q] * w->loxa[i * n + q];
            e += t;
        }
        gu[i] = a;
        err[i] = gamma * e;
    }
    double e_sig = 0, e_u = rho_u;
    if (k > 0) {
        LC_WORK_MAT(L, k * k);
        LC_WORK(double, col, k, LC_P);
        for (int a = 0; a < k; a++) {   /* Cholesky of (I - D)_AA */
            for (int b = 0; b <= a; b++) {
                double s = w->M[(size_t)A[a] * p + A[b]];
                for (int c = 0; c < b; c++) s -= L[a * k + c] * L[b * k + c];
                if (a == b) {
                    if (!(s > 0)) return INFINITY;
                    L[a * k + a] = sqrt(s);
                } else {
                    L[a * k + b] = s / L[b * k + b];
                }
            }
        }
        double fro = 0;
        for (int j = 0; j < k; j++) {   /* ||L^-1||_F, column by column */
            for (int a = 0; a < k; a++) {
                double s = (a == j) ? 1.0 : 0.0;
                for (int c = 0; c < a; c++) s -= L[a * k + c] * col[c];
                col[a] = s / L[a * k + a];
                fro += col[a] * col[a];
            }
        }
        fro = sqrt(fro) * 1.01;
        const double lam = 1.0 / (fro * fro) - 4 * k * 2.220446049250313e-16 * d->lam_max_M - d->dM;
        if (!(lam > 0)) return INFINITY;
        double rb = 0;
        for (int a = 0; a < k; a++) {
            const int i = A[a];
            const double t = pt[i] > 0 ? hi[i] : lo[i];
            const double v = fabs(gu[i] - t) + err[i];
            rb += v * v;
        }
        e_sig = rho_u / sqrt(lam) + sqrt(rb) / lam;
        e_u = rho_u + sqrt(rb) / sqrt(lam);
    }
    for (int a = 0; a < k; a++)
        if (!(pt[A[a]] * sig[A[a]] > e_sig)) return INFINITY;
    for (int i = 0; i < p; i++) {
        if (pt[i]) continue;
        const double su = hi[i] - gu[i], sl = gu[i] - lo[i];
        const double mg = (su < sl ? su : sl) - err[i];
        if (!(mg > e_u * w->sqrt_Mii[i])) return INFINITY;
    }
    return e_u * d->h_first * (1 + 1e-12);
}


/* Units whose pivot in the Cholesky factor of (I - D)_AA falls below this share of their
 * diagonal are dependent on the active units before them (in index order) and are left out. */
#define LC_DEPENDENT 1e-10

/* The single-pivot active-set search of a network without a convergence certificate, as
 * Polisher._pivot_search: from the pattern pat, up to psteps solves; each solves the units
 * of pat that are independent of those before them, then moves the one unit of largest
 * violation (an active unit of the wrong sign leaves, an inactive one beyond a threshold
 * enters); with no violation the point is certified (lc_certify).  A pattern met before
 * ends the search.  L: p x p work space.  Returns 1 with ufirst, *bound when certified. */
static int lc_pivot(const lc_dims *d, const lc_weights *w, const double *x, const double *zeta,
                    const double *lo, const double *hi, int8_t *pat, double *L, double *ufirst,
                    double *bound, int32_t *solves)
{
    const int p = d->p;
    LC_WORK(int, A, p, LC_P);
    LC_WORK(double, sig, p, LC_P);
    LC_WORK(double, t, p, LC_P);
    LC_WORK(double, y, p, LC_P);
    LC_WORK(double, vn, p, LC_P);
    LC_WORK(double, uf, d->m > 0 ? d->m : 1, LC_M1);
    LC_WORK(uint64_t, seen, d->psteps > 0 ? d->psteps : 1, LC_PS);
    for (int step = 0; step < d->psteps; step++) {
        (*solves)++;
        int k = 0;
        for (int i = 0; i < p; i++) {   /* Cholesky, row by row, of the independent active units */
            sig[i] = 0;
            if (!pat[i]) continue;
            double s = w->M[(size_t)i * p + i];
            for (int b = 0; b < k; b++) {
                double r = w->M[(size_t)i * p + A[b]];
                for (int c = 0; c < b; c++) r -= L[(size_t)k * p + c] * L[(size_t)b * p + c];
                r /= L[(size_t)b * p + b];
                L[(size_t)k * p + b] = r;
                s -= r * r;
            }
            if (!(s > LC_DEPENDENT * w->M[(size_t)i * p + i])) { pat[i] = 0; continue; }
            L[(size_t)k * p + k] = sqrt(s);
            double ti = pat[i] > 0 ? hi[i] : lo[i];
            if (w->var[i] < 0)   /* general unit: threshold moved inward, as in Polisher.solve */
                ti -= (pat[i] > 0 ? 1.0 : -1.0) * 16 * d->gamma * (1.0 + fabs(ti) + fabs(zeta[i]));
            t[k] = zeta[i] - ti;
            A[k++] = i;
        }
        for (int a = 0; a < k; a++) {          /* L y = t */
            double s = t[a];
            for (int c = 0; c < a; c++) s -= L[(size_t)a * p + c] * y[c];
            y[a] = s / L[(size_t)a * p + a];
        }
        for (int a = k - 1; a >= 0; a--) {     /* L' sig_A = y */
            double s = y[a];
            for (int c = a + 1; c < k; c++) s -= L[(size_t)c * p + a] * sig[A[c]];
            sig[A[a]] = s / L[(size_t)a * p + a];
        }
        /* v = zeta + D sigma, by the rows of the active units (D is symmetric up to its
         * rounding, so that the sums run over contiguous memory; v only picks the pivot) */
        for (int i = 0; i < p; i++) vn[i] = zeta[i];
        for (int a = 0; a < k; a++) {
            const double sa = sig[A[a]];
            const double *Da = w->D + (size_t)A[a] * p;
            for (int i = 0; i < p; i++) vn[i] += sa * Da[i];
        }
        double worst = 0;
        int jw = -1;
        for (int i = 0; i < p; i++) {          /* the largest violation, first on ties */
            double viol;
            if (pat[i]) {
                viol = pat[i] > 0 ? -sig[i] : sig[i];
            } else {
                const double up = vn[i] - hi[i], dn = lo[i] - vn[i];
                viol = up > dn ? up : dn;
            }
            if (viol > worst) { worst = viol; jw = i; }
        }
        if (jw < 0) {
            const double b = lc_certify(d, w, x, sig, pat, lo, hi, uf);
            if (b <= d->tol) {
                for (int q = 0; q < d->m; q++) ufirst[q] = uf[q];
                *bound = b;
                return 1;
            }
            return 0;
        }
        pat[jw] = pat[jw] ? 0 : (vn[jw] > hi[jw] ? 1 : -1);
        uint64_t h = 14695981039346656037ULL;   /* FNV-1a of the pattern */
        for (int i = 0; i < p; i++) h = (h ^ (uint8_t)pat[i]) * 1099511628211ULL;
        for (int q = 0; q < step; q++)
            if (seen[q] == h) return 0;
        seen[step] = h;
    }
    return 0;
}

/* Verified polish from iterate v (double), as Polisher.polish(singular="fail"):
 * returns 1 and writes ufirst, *bound when a point within tol is certified. */
static int lc_polish(const lc_dims *d, const lc_weights *w, const double *x, const double *zeta,
                     const double *lo, const double *hi, const double *v, double *ufirst, double *bound,
                     int32_t *solves)
{
    const int p = d->p;
    LC_WORK(int8_t, pat, p, LC_P);
    LC_WORK(int8_t, nxt, p, LC_P);
    LC_WORK(int, A, p, LC_P);
    LC_WORK(double, sig, p, LC_P);
    LC_WORK(double, t, p, LC_P);
    LC_WORK_MAT(L, p * p);
    LC_WORK(double, y, p, LC_P);
    LC_WORK(double, uf, d->m > 0 ? d->m : 1, LC_M1);
    for (int i = 0; i < p; i++) pat[i] = (int8_t)((v[i] > hi[i]) - (v[i] < lo[i]));
    if (d->psteps && lc_cache_law(d, w, x, pat, ufirst, bound)) {  /* a cached law, certified */
        (*solves)++;
        return 1;
    }
    if (d->psteps && lc_cache_locate(d, w, x, pat, lo, hi, sig)) {  /* the cached region, if any */
        (*solves)++;
        const double b = lc_certify(d, w, x, sig, NULL, lo, hi, uf);
        if (b <= d->tol) {
            for (int q = 0; q < d->m; q++) ufirst[q] = uf[q];
            *bound = b;
            return 1;
        }
    }
    if (!d->certified)   /* state constraints: the single-pivot search */
        return d->psteps ? lc_pivot(d, w, x, zeta, lo, hi, pat, L, ufirst, bound, solves) : 0;
    for (int step = 0; step < d->psteps; step++) {
        int k = 0;
        for (int i = 0; i < p; i++) {
            sig[i] = 0;
            if (pat[i]) A[k++] = i;
        }
        int wrong = 0, chol_fail = 0;
        (*solves)++;
        if (k > 0) {
            for (int a = 0; a < k; a++) {
                const int i = A[a];
                double ti = pat[i] > 0 ? hi[i] : lo[i];
                if (w->var[i] < 0)   /* general unit: threshold moved inward, as in Polisher.solve */
                    ti -= (pat[i] > 0 ? 1.0 : -1.0) * 16 * d->gamma * (1.0 + fabs(ti) + fabs(zeta[i]));
                t[a] = zeta[i] - ti;
            }
            /* Cholesky of (I - D)_AA, lower, in L (k x k) */
            for (int a = 0; a < k && !wrong; a++) {
                for (int b = 0; b <= a; b++) {
                    double s = w->M[(size_t)A[a] * p + A[b]];
                    for (int c = 0; c < b; c++) s -= L[a * k + c] * L[b * k + c];
                    if (a == b) {
                        if (!(s > 0)) { wrong = chol_fail = 1; break; }
                        L[a * k + a] = sqrt(s);
                    } else {
                        L[a * k + b] = s / L[b * k + b];
                    }
                }
            }
            if (!wrong) {
                for (int a = 0; a < k; a++) {          /* L y = t */
                    double s = t[a];
                    for (int c = 0; c < a; c++) s -= L[a * k + c] * y[c];
                    y[a] = s / L[a * k + a];
                }
                for (int a = k - 1; a >= 0; a--) {     /* L' sig_A = y */
                    double s = y[a];
                    for (int c = a + 1; c < k; c++) s -= L[c * k + a] * sig[A[c]];
                    sig[A[a]] = s / L[a * k + a];
                }
            }
            if (!wrong) {
                for (int a = 0; a < k; a++) {
                    const int i = A[a];
                    if ((pat[i] > 0 && sig[i] < 0) || (pat[i] < 0 && sig[i] > 0)) wrong = 1;
                }
            }
        }
        if (chol_fail)
            for (int i = 0; i < p; i++) sig[i] = 0;  /* a failed solve leaves sigma = 0, as numpy */
        /* next set: the pattern of D sigma + zeta; a set that moves is certified only at
         * the last step (as Polisher.polish) */
        int moved = 0;
        for (int i = 0; i < p; i++) {
            double vn = zeta[i];
            for (int a = 0; a < k; a++) vn += w->D[(size_t)i * p + A[a]] * sig[A[a]];
            const int8_t q = (int8_t)((vn > hi[i]) - (vn < lo[i]));
            moved |= (q != pat[i]);
            nxt[i] = q;
        }
        if (!wrong && (!moved || step == d->psteps - 1)) {
            const double b = lc_certify(d, w, x, sig, pat, lo, hi, uf);
            if (b <= d->tol) {
                for (int q = 0; q < d->m; q++) ufirst[q] = uf[q];
                *bound = b;
                return 1;
            }
        }
        if (!moved) break;
        for (int i = 0; i < p; i++) pat[i] = nxt[i];
    }
    return 0;
}
#endif /* LC_POLISH */


/* First move from unit activations sd (double), clipped onto the input bounds. */
static void lc_output(const lc_dims *d, const lc_weights *w, const double *x, const double *sd, double *u)
{
    const int n = d->n, m = d->m, p = d->p, nu = d->nu;
    for (int k = 0; k < m; k++) {
        double acc = 0, acc2 = 0;
        for (int i = 0; i < n; i++) acc += x[i] * w->Yf[k * n + i];
        for (int i = 0; i < p; i++) acc2 += sd[i] * w->WfT[(size_t)i * nu + k];
        double uk = acc + acc2;
        uk = uk < w->first_lo[k] ? w->first_lo[k] : uk;
        u[k] = uk > w->first_hi[k] ? w->first_hi[k] : uk;
    }
}

/* One state, in double, as the numpy backend of lurie_cert.fasteval: layers with
 * the Lipschitz exit (certified networks), the verified polish on its schedule,
 * and at the cap the a priori bound (inside the region) or the gap certificate
 * of the last iterate.  Returns the layers used; writes u (first move), *bound,
 * *polished and *solves. */
static int lc_eval_one(const lc_dims *d, const lc_weights *w, const double *x, int inside,
                       double *u, double *bound, int *polished, int32_t *solves)
{
    const int n = d->n, p = d->p, depth = d->depth;
    LC_WORK(double, lo, p, LC_P);
    LC_WORK(double, hi, p, LC_P);
    LC_WORK(double, z, p, LC_P);
    LC_WORK(double, v, p, LC_P);
    LC_WORK(double, vn, p, LC_P);
    LC_WORK(double, s, p, LC_P);
#if LC_POLISH
    LC_WORK(double, zeta, p, LC_P);
    LC_WORK(int8_t, last, p, LC_P);
#endif
    lc_thr(w, n, p, x, lo, hi);
    for (int i = 0; i < p; i++) {
        double a = w->c0d[i];
        for (int k = 0; k < n; k++) a += x[k] * w->C1d[k * p + i];
        z[i] = a;
        v[i] = 0;
#if LC_POLISH
        double b = w->z0[i];
        for (int k = 0; k < n; k++) b += w->Zx[i * n + k] * x[k];
        zeta[i] = b;
        last[i] = 2;
#endif
    }
    *polished = 0;
    *solves = 0;
    double blast = INFINITY;
    for (int j = 1; j <= depth; j++) {
        const int cap = (j == depth);
        for (int i = 0; i < p; i++) {
            const double c = v[i] < lo[i] ? lo[i] : (v[i] > hi[i] ? hi[i] : v[i]);
            s[i] = v[i] - c;
            vn[i] = z[i];
        }
        for (int k = 0; k < p; k++) {   /* row form: p independent sums */
            const double sk = s[k], vk = v[k];
            for (int i = 0; i < p; i++) vn[i] += sk * w->B1d[k * p + i];
            if (!d->kzero)
                for (int i = 0; i < p; i++) vn[i] += vk * w->A1d[k * p + i];
        }
        double blip = INFINITY;
        if (d->certified && (d->early || (cap && !inside))) {
            double ss = 0;
            for (int k = 0; k < p; k++) {   /* (L' d)_k, L lower triangular */
                double y = 0;
                for (int i = k; i < p; i++) y += (vn[i] - v[i]) * w->Ld[i * p + k];
                ss += y * y;
            }
            blip = d->factor * sqrt(ss);
        }
        blast = blip;
        for (int i = 0; i < p; i++) v[i] = vn[i];
        if (d->early && blip <= d->tol) {
            for (int i = 0; i < p; i++) {
                const double c = v[i] < lo[i] ? lo[i] : (v[i] > hi[i] ? hi[i] : v[i]);
                s[i] = v[i] - c;
            }
            lc_output(d, w, x, s, u);
            *bound = blip;
            return j;
        }
#if LC_POLISH
        if (!cap && d->early && d->psteps && j >= d->pfirst && (j - d->pfirst) % d->pevery == 0) {
            int changed = 0;
            for (int i = 0; i < p; i++) {
                const int8_t q = (int8_t)((v[i] > hi[i]) - (v[i] < lo[i]));
                changed |= (q != last[i]);
                last[i] = q;
            }
            if (changed && lc_polish(d, w, x, zeta, lo, hi, v, u, bound, solves)) {
                *polished = 1;
                return j;
            }
        }
#endif
        if (cap) break;
    }
    for (int i = 0; i < p; i++) {
        const double c = v[i] < lo[i] ? lo[i] : (v[i] > hi[i] ? hi[i] : v[i]);
        s[i] = v[i] - c;
    }
    lc_output(d, w, x, s, u);
    double b;
    if (!d->early && depth > 0) {   /* fixed depth: the a priori bound inside, a posteriori outside */
        b = (d->certified && inside) ? d->eb : blast;
    } else {                        /* the cap: the best of Lipschitz, a priori and gap bounds */
        LC_WORK(double, ug, d->m > 0 ? d->m : 1, LC_M1);
        b = blast;
        if (d->certified && inside && d->eb < b) b = d->eb;
#if LC_POLISH
        const double bg = lc_certify(d, w, x, s, NULL, lo, hi, ug);
        if (bg < b) {
            b = bg;
            for (int k = 0; k < d->m; k++) u[k] = ug[k];
        }
#else
        (void)ug;
#endif
    }
    *bound = b;
    return depth;
}

#endif /* LURIE_POLISH_CORE_H */
