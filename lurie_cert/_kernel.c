/* Batched evaluation of a lurie-cert network: certified early exit and verified polish.
 *
 * The same steps as the numpy backend of lurie_cert/fasteval.py (the reference):
 *
 *     zeta = x C1 + c0,  v_0 = 0,
 *     s_j   = v_j - clip(v_j, lo(x), hi(x))              (dead zone)
 *     v_j+1 = v_j A1 + s_j B1 + zeta                     (A1 = K', B1 = ((I-K) D)')
 *     b_j+1 = factor ||(v_j+1 - v_j) R||,  R = P^(1/2)   (a posteriori, docs/design-notes.md §5)
 *
 * A state stops at the first layer with b <= tol (certified networks), or
 * when the verified polish (lurie_cert/polish.py) certifies a point within
 * tol; it never runs past `depth`.  The polish is tried from layer pfirst,
 * every pevery layers, when the units' active set differs from the last one
 * tried: it solves the fixed point on that set (a Cholesky factorisation of
 * (I - D)_AA), certifies the point by its duality gap, and takes up to
 * psteps active-set steps (the pattern of D sigma + zeta).  The first move
 * is clipped onto the input bounds.
 *
 * Speed: LW states run side by side in SIMD lanes for the layers (a layer is
 * a chain of dependent multiply-adds per state, so lanes across states are
 * what fill the vector units); a lane whose state exits is refilled with the
 * next state at once.  The polish and the output are scalar, in double.
 * ||d R||^2 = d'Pd = ||L'd||^2 with P = L L' (triangular: half the work),
 * computed only when the cheap lower bound lambda_min(P) ||d||^2 cannot
 * already rule the exit out (`cheap` absorbs the rounding), so the exit
 * decisions are those of the reference.
 *
 * In float mode the reported Lipschitz bound is honest: from the float
 * iterate w the kernel takes one layer T(w) in double and reports
 * c/(1-rate) ||T(w) - w||_P, which holds for any w (Banach).
 *
 * No dynamic memory: work arrays are variable-length arrays on the stack.
 * Compiled at install time through _kernel_ext.c (setup.py), loaded by
 * lurie_cert.fasteval.  The file includes itself twice (double, float) to
 * share one body.
 */
#ifndef LC_BODY
#define LC_BODY
#include "_polish_core.h"

#define LC_INLINE static inline __attribute__((always_inline))
#ifndef LC_CLONES   /* SIMD variants of the batch entry points (_kernel_ext.c), else plain code */
#define LC_CLONES
#endif

#define REAL double
#define SUF(x) x##_f64
#define LC_F32 0
#ifndef LW64
#define LW64 8
#endif
#define LW LW64
#define LC_SQRT sqrt
#define LC_INT int64_t
#include "_kernel.c"  /* itself: a quoted include is found beside the including file */
#undef REAL
#undef SUF
#undef LC_F32
#undef LW
#undef LC_SQRT
#undef LC_INT

#define REAL float
#define SUF(x) x##_f32
#define LC_F32 1
#ifndef LW32
#define LW32 16
#endif
#define LW LW32
#define LC_SQRT sqrtf
#define LC_INT int32_t
#include "_kernel.c"
#undef REAL
#undef SUF
#undef LC_F32
#undef LW
#undef LC_SQRT
#undef LC_INT

int lc_abi_version(void) { return LC_ABI_VERSION; }

/* The one-state path of the C export (lc_eval_one), over a batch: a scalar reference. */
int64_t lc_eval_scalar(const lc_dims *d, const lc_weights *w, const double *X, const uint8_t *inside,
                       double *U, int32_t *layers, double *bound, uint8_t *polished, int32_t *solves)
{
    for (int64_t r = 0; r < d->N; r++) {
        int pol = 0;
        layers[r] = lc_eval_one(d, w, X + r * d->n, inside[r], U + r * d->m, bound + r, &pol, solves + r);
        polished[r] = (uint8_t)pol;
    }
    return d->N;
}

#else /* ---------------------------------------------------------- body */

/* Output of one finished state from its iterate v (Lipschitz exit or cap):
 * u = Yf x + Wf s(v), first move clipped; at the cap the gap certificate of
 * s(v) is tried too and the better bound kept. `blip` is the bound so far:
 * the Lipschitz one (lip = 1; in float mode replaced by the honest one), the
 * a priori one, or INFINITY. */
LC_INLINE void SUF(lc_finish)(const lc_dims *d, const lc_weights *w, const int p, const double *x,
                              const REAL *v, const REAL *lo, const REAL *hi, const double *lod,
                              const double *hid, double blip, int lip, int at_cap, int inside,
                              double *u, double *bound)
{
    const int n = d->n, m = d->m, nu = d->nu;
    double sd[p];
    (void)lo; (void)hi;
    /* The output map in double, from the iterate and the double thresholds: the map whose
     * error the bounds below are about (float32 thresholds would move sigma by |t| eps32). */
    for (int i = 0; i < p; i++) {
        const double vi = (double)v[i];
        double c = vi < lod[i] ? lod[i] : vi;
        c = c > hid[i] ? hid[i] : c;
        sd[i] = vi - c;
    }
    double out_err = 0;  /* rounding of the output map's sums (float mode), gamma_k sum |terms| */
    for (int k = 0; k < m; k++) {
        double acc = 0, acc2 = 0, mag = 0;
        for (int i = 0; i < n; i++) { acc += x[i] * w->Yf[k * n + i]; mag += fabs(x[i] * w->Yf[k * n + i]); }
        for (int i = 0; i < p; i++) {
            acc2 += sd[i] * w->WfT[(size_t)i * nu + k];
            mag += fabs(sd[i] * w->WfT[(size_t)i * nu + k]);
        }
        double uk = acc + acc2;
        const double ek = mag * (n + p + 2) * 2.220446049250313e-16 * 1.01;
        out_err = ek > out_err ? ek : out_err;
        uk = uk < w->first_lo[k] ? w->first_lo[k] : uk;
        u[k] = uk > w->first_hi[k] ? w->first_hi[k] : uk;
    }
    double b = blip;
    (void)lip;
    (void)out_err;
#if LC_F32
    if (d->certified && lip) {
        double wv[p], tw[p], y[p];
        for (int k = 0; k < p; k++) { tw[k] = w->c0d[k]; wv[k] = (double)v[k]; y[k] = 0; }
        for (int i = 0; i < n; i++)
            for (int k = 0; k < p; k++) tw[k] += x[i] * w->C1d[i * p + k];
        for (int i = 0; i < p; i++) {
            double c = wv[i] < lod[i] ? lod[i] : wv[i];
            c = c > hid[i] ? hid[i] : c;
            const double si = wv[i] - c, wi = wv[i];
            for (int k = 0; k < p; k++) tw[k] += si * w->B1d[i * p + k];
            if (!d->kzero)
                for (int k = 0; k < p; k++) tw[k] += wi * w->A1d[i * p + k];
        }
        for (int i = 0; i < p; i++) {
            const double di = tw[i] - wv[i];
            for (int k = 0; k < p; k++) y[k] += di * w->Rd[i * p + k];
        }
        double ss = 0;
        for (int k = 0; k < p; k++) ss += y[k] * y[k];
        b = d->factor1 * sqrt(ss) * (1 + 1e-12) + out_err;
    }
#endif
    if (at_cap) {
        double sg[p], ug[m > 0 ? m : 1];
        for (int i = 0; i < p; i++) {   /* the gap certificate is in double, from the iterate */
            const double vi = (double)v[i];
            sg[i] = vi - (vi < lod[i] ? lod[i] : (vi > hid[i] ? hid[i] : vi));
        }
        if (d->certified && inside && !LC_F32 && d->eb < b) b = d->eb;  /* a priori: exact layers only */
        const double bg = lc_certify(d, w, x, sg, NULL, lod, hid, ug);
        if (bg < b) {
            b = bg;
            for (int k = 0; k < m; k++) u[k] = ug[k];
        }
    }
    *bound = b;
}

LC_INLINE void SUF(lc_run)(const lc_dims *d, const lc_weights *w, const int p, const double *X,
                           const uint8_t *inside, double *U, int32_t *layers, double *bound,
                           uint8_t *polished, int32_t *solves)
{
    /* one vector = one unit of LW states (GCC vector extension; plain SIMD) */
    typedef REAL vr __attribute__((vector_size(LW * sizeof(REAL)), aligned(sizeof(REAL))));  /* no alignment assumed: GCC 12 -O3 merged lane stores into aligned vector stores on a misaligned stack array */
    typedef LC_INT vi __attribute__((vector_size(LW * sizeof(REAL)), aligned(sizeof(REAL))));
    const int n = d->n, m = d->m, depth = d->depth;
    const REAL *A1 = (const REAL *)w->A1, *B1 = (const REAL *)w->B1;
    const REAL *C1 = (const REAL *)w->C1, *c0 = (const REAL *)w->c0, *L = (const REAL *)w->L;
    vr v[p], vn[p], s[p], z[p], lo[p], hi[p], dd, ss = {0};
    int64_t who[LW];
    int j[LW];
    double lod[LW][p], hid[LW][p], zd[LW][p];   /* per lane, double: thresholds and zeta */
    int8_t last[LW][p];                          /* the last active set polished */
    REAL loc[p], hic[p];
    const REAL tol = (REAL)d->tol, factor = (REAL)d->factor, cheap = (REAL)d->cheap;
    for (int i = 0; i < p; i++) { loc[i] = (REAL)w->lo0[i]; hic[i] = (REAL)w->hi0[i]; }
    int64_t next = 0;
    int active = 0;

    /* load the next state into lane q (or park the lane) */
#define LC_LOAD(q)                                                                    \
    do {                                                                              \
        if (next < d->N) {                                                            \
            const int64_t r_ = next++;                                                \
            const double *x_ = X + r_ * n;                                            \
            who[q] = r_; j[q] = 0; active++; solves[r_] = 0; polished[r_] = 0;       \
            lc_thr(w, n, p, x_, lod[q], hid[q]);                                      \
            if (d->const_thr) {                                                       \
                for (int i = 0; i < p; i++) { lo[i][q] = loc[i]; hi[i][q] = hic[i]; } \
            } else {                                                                  \
                for (int i = 0; i < p; i++) { lo[i][q] = (REAL)lod[q][i]; hi[i][q] = (REAL)hid[q][i]; } \
            }                                                                         \
            if (d->psteps)                                                            \
                for (int i = 0; i < p; i++) {                                         \
                    double a_ = w->z0[i];                                             \
                    for (int k = 0; k < n; k++) a_ += w->Zx[i * n + k] * x_[k];       \
                    zd[q][i] = a_; last[q][i] = 2;                                    \
                }                                                                     \
            for (int k = 0; k < p; k++) z[k][q] = 0;                                  \
            for (int i = 0; i < n; i++) {                                             \
                const REAL xi = (REAL)x_[i];                                          \
                for (int k = 0; k < p; k++) z[k][q] += xi * C1[i * p + k];            \
            }                                                                         \
            for (int k = 0; k < p; k++) { z[k][q] += c0[k]; v[k][q] = 0; }            \
        } else {                                                                      \
            who[q] = -1;                                                              \
            for (int k = 0; k < p; k++) { z[k][q] = 0; v[k][q] = 0; lo[k][q] = 0; hi[k][q] = 0; } \
        }                                                                             \
    } while (0)

    if (depth == 0) {  /* no layer: u from v = 0, with the gap certificate */
        for (int64_t r = 0; r < d->N; r++) {
            REAL v0[p], l0[p], h0[p];
            double ld[p], hd[p];
            lc_thr(w, n, p, X + r * n, ld, hd);
            for (int i = 0; i < p; i++) { v0[i] = 0; l0[i] = (REAL)ld[i]; h0[i] = (REAL)hd[i]; }
            layers[r] = 0;
            solves[r] = 0;
            polished[r] = 0;
            SUF(lc_finish)(d, w, p, X + r * n, v0, l0, h0, ld, hd, INFINITY, 0, 1, inside[r],
                           U + r * m, bound + r);
        }
        return;
    }
    /* Layer 1 from v = 0 is v = zeta exactly when 0 lies within every unit's thresholds
     * (s(0) = 0): for a state just loaded it is set here, in its lane, and polished at once;
     * a state certified at layer 1 then never costs a vector layer.  Otherwise (or when the
     * Lipschitz exit could already fire) the vector layer computes it as for any layer. */
    const int first_here = d->early && d->psteps && depth > 1 && d->pfirst == 1;
    double vd1[p];
    for (int l = 0; l < LW; l++) LC_LOAD(l);
    while (active > 0) {
        for (int l = 0; first_here && l < LW; l++) {
            while (who[l] >= 0 && j[l] == 0) {
                int ok = 1;
                for (int i = 0; i < p && ok; i++) ok = !((REAL)0 < lo[i][l]) && !((REAL)0 > hi[i][l]);
                if (ok && d->certified) {   /* as the vector layer's exit test: ||zeta - 0||^2 */
                    REAL dz = z[0][l] * z[0][l];
                    for (int k = 1; k < p; k++) dz += z[k][l] * z[k][l];
                    ok = !(dz <= cheap);
                }
                if (!ok) break;
                const int64_t r = who[l];
                for (int i = 0; i < p; i++) {
                    v[i][l] = z[i][l];
                    vd1[i] = (double)z[i][l];
                    last[l][i] = (int8_t)((z[i][l] > hi[i][l]) - (z[i][l] < lo[i][l]));
                }
                j[l] = 1;
                if (!lc_polish(d, w, X + r * n, zd[l], lod[l], hid[l], vd1, U + r * m, bound + r, solves + r))
                    break;
                layers[r] = 1;
                polished[r] = 1;
                active--;
                LC_LOAD(l);
            }
        }
        if (active == 0) break;
        for (int i = 0; i < p; i++) {       /* s = v - clip(v, lo, hi), blend by masks */
            vr c = v[i];
            vi mk = c < lo[i];
            c = (vr)((mk & (vi)lo[i]) | (~mk & (vi)c));
            mk = c > hi[i];
            c = (vr)((mk & (vi)hi[i]) | (~mk & (vi)c));
            s[i] = v[i] - c;
        }
        if (d->kzero) {
            for (int k = 0; k < p; k++) {
                vr acc = s[0] * B1[k];
                for (int i = 1; i < p; i++) acc += s[i] * B1[i * p + k];
                vn[k] = acc + z[k];
            }
        } else {
            for (int k = 0; k < p; k++) {
                vr a = v[0] * A1[k], b = s[0] * B1[k];
                for (int i = 1; i < p; i++) { a += v[i] * A1[i * p + k]; b += s[i] * B1[i * p + k]; }
                vn[k] = (a + b) + z[k];
            }
        }
        /* exit test: ||d||_2 first, the P-norm only if the exit is possible */
        int need = 0;
        if (d->certified) {
            dd = (vn[0] - v[0]) * (vn[0] - v[0]);
            for (int k = 1; k < p; k++) dd += (vn[k] - v[k]) * (vn[k] - v[k]);
            for (int l = 0; l < LW; l++)
                if (who[l] >= 0 && ((d->early && dd[l] <= cheap) ||
                                    (j[l] + 1 >= depth && (d->early || !inside[who[l]] || LC_F32))))
                    need = 1;
            if (need) {
                ss = ss - ss;
                for (int k = 0; k < p; k++) {   /* (L' d)_k, L lower triangular: i >= k */
                    vr y = (vn[k] - v[k]) * L[k * p + k];
                    for (int i = k + 1; i < p; i++) y += (vn[i] - v[i]) * L[i * p + k];
                    ss += y * y;
                }
            }
        }
        for (int k = 0; k < p; k++) v[k] = vn[k];
        for (int l = 0; l < LW; l++) {
            const int64_t r = who[l];
            if (r < 0) continue;
            j[l]++;
            const int last_layer = (j[l] >= depth);
            const int have_b = need && ((d->early && dd[l] <= cheap) ||
                                        (last_layer && (d->early || !inside[r] || LC_F32)));
            double blip = INFINITY;
            int done = 0;
            if (have_b) {
                const REAL b = factor * LC_SQRT(ss[l]);  /* rounded as numpy does */
                blip = (double)b;
                if (d->early && b <= tol) done = 1;
            }
            if (!d->early && !last_layer) continue;
            REAL vl[p], ll[p], hl[p];
            if (!done && !last_layer && d->psteps && j[l] >= d->pfirst && (j[l] - d->pfirst) % d->pevery == 0) {
                int changed = 0;
                for (int i = 0; i < p; i++) {
                    const int8_t q = (int8_t)((v[i][l] > hi[i][l]) - (v[i][l] < lo[i][l]));
                    changed |= (q != last[l][i]);
                    last[l][i] = q;
                }
                if (changed) {
                    double vd[p];
                    for (int i = 0; i < p; i++) vd[i] = (double)v[i][l];
                    if (lc_polish(d, w, X + r * n, zd[l], lod[l], hid[l], vd, U + r * m, bound + r,
                                  solves + r)) {
                        layers[r] = j[l];
                        polished[r] = 1;
                        active--;
                        LC_LOAD(l);
                        continue;
                    }
                }
            }
            if (!done && !last_layer) continue;
            for (int k = 0; k < p; k++) { vl[k] = v[k][l]; ll[k] = lo[k][l]; hl[k] = hi[k][l]; }
            layers[r] = j[l];
            int lip = have_b;
            if (!done && !d->early && d->certified && inside[r] && !LC_F32) { blip = d->eb; lip = 0; }  /* fixed depth */
            SUF(lc_finish)(d, w, p, X + r * n, vl, ll, hl, lod[l], hid[l], blip, lip,
                           !done && d->early, inside[r], U + r * m, bound + r);
            active--;
            LC_LOAD(l);
        }
    }
#undef LC_LOAD
}

/* Evaluate the N states of X (N x n, double): U (N x m), layers, bound, polished, solves. */
LC_CLONES int64_t SUF(lc_eval)(const lc_dims *d, const lc_weights *w, const double *X, const uint8_t *inside,
                     double *U, int32_t *layers, double *bound, uint8_t *polished, int32_t *solves)
{
    switch (d->p) {   /* constant unit counts let the compiler unroll the unit loops */
    case 10: SUF(lc_run)(d, w, 10, X, inside, U, layers, bound, polished, solves); break;
    case 20: SUF(lc_run)(d, w, 20, X, inside, U, layers, bound, polished, solves); break;
    default: SUF(lc_run)(d, w, d->p, X, inside, U, layers, bound, polished, solves); break;
    }
    return d->N;
}

#endif
