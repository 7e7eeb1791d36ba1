/* The fused CPU step of SGAOptimizer: the tensors of one parameter group in one pass per element.
 *
 * It ports, element by element, the per-tensor torch path of torchsga/optim/_core.py:
 *   decay_and_fold_   t = t * g;  flush_subnormals_: t = 0 where |t| <= tiny (hardshrink: NaN passes,
 *                     and -0 becomes +0);  t = t + e   (e absent where p.grad is None)
 *   scale_directions  d = t * f
 *   ascend_along_     p = fma(d, lr, p)   (add_scaled_: torch's CPU add_(alpha=lr) is one FMA there)
 * with g, f and lr given in the tensor's dtype, so that each operation rounds as torch's does. The
 * build has -ffp-contract=off: the only fused operation is the explicit fma(). The loops are compiled
 * for AVX2 with FMA (a function attribute), and are called only where the CPU has them
 * (torchsga_sga_step_supported); elsewhere the optimizer runs the torch path. torchsga/optim/_fused.py
 * loads this library and checks its bits against the torch path before it uses it.
 */
#include <float.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#ifndef TORCHSGA_BUILD_KEY
#error "compile with -DTORCHSGA_BUILD_KEY=\"...\" (torchsga/optim/_step_build.py does)"
#endif

/* The key of the source and flags this library was built from (torchsga/optim/_step_build.py). */
const char *torchsga_build_key(void) { return TORCHSGA_BUILD_KEY; }

#if defined(__x86_64__) || defined(__i386__)
#define FMA_TARGET __attribute__((target("avx2,fma")))

/* 1 where the CPU runs the AVX2+FMA loops below, else 0 (then they must not be called). */
int torchsga_sga_step_supported(void) {
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
}
#else
#define FMA_TARGET
int torchsga_sga_step_supported(void) { return 0; }
#endif

/* One tensor: n entries of the parameter p, its trace t and its eligibility e (NULL: none). */
#define STEP_LOOP(REAL, FABS, FMA, TINY, FLUSH)                                                           \
    if (e != NULL) {                                                                               \
        for (int64_t i = 0; i < n; i++) {                                                          \
            REAL x = t[i] * g;                                                                     \
            if (FLUSH) x = FABS(x) <= (TINY) ? (REAL)0 : x;                                        \
            x = x + e[i];                                                                          \
            t[i] = x;                                                                              \
            p[i] = FMA(x * f, lr, p[i]);                                                           \
        }                                                                                          \
    } else {                                                                                       \
        for (int64_t i = 0; i < n; i++) {                                                          \
            REAL x = t[i] * g;                                                                     \
            if (FLUSH) x = FABS(x) <= (TINY) ? (REAL)0 : x;                                        \
            t[i] = x;                                                                              \
            p[i] = FMA(x * f, lr, p[i]);                                                           \
        }                                                                                          \
    }

FMA_TARGET static void step_f32(int64_t n, float *restrict p, float *restrict t, const float *restrict e,
                                float g, float f, float lr, int flush) {
    if (flush) {
        STEP_LOOP(float, fabsf, fmaf, FLT_MIN, 1)
    } else {
        STEP_LOOP(float, fabsf, fmaf, FLT_MIN, 0)
    }
}

FMA_TARGET static void step_f64(int64_t n, double *restrict p, double *restrict t, const double *restrict e,
                                double g, double f, double lr) {
    STEP_LOOP(double, fabs, fma, DBL_MIN, 0)
}

/* The step of `count` tensors: tensor k has sizes[k] entries at params[k], traces[k] and
 * eligibilities[k] (NULL where its grad is None), and the factor factors[k * factor_stride]
 * (stride 0: one factor for all, a constant baseline; 1: one per tensor, a running one).
 * flush: set |t| <= FLT_MIN to +0 after the decay (float32 only; ignored for float64, as in torch's
 * path). Returns 0, or -1 where the CPU lacks AVX2/FMA (nothing is written then). */
FMA_TARGET int torchsga_sga_step_f32(int64_t count, float *const *params, float *const *traces,
                                     const float *const *eligibilities, const int64_t *sizes, float g,
                                     const float *factors, int64_t factor_stride, float lr, int flush) {
    if (!torchsga_sga_step_supported()) return -1;
    for (int64_t k = 0; k < count; k++)
        step_f32(sizes[k], params[k], traces[k], eligibilities[k], g, factors[k * factor_stride], lr, flush);
    return 0;
}

FMA_TARGET int torchsga_sga_step_f64(int64_t count, double *const *params, double *const *traces,
                                     const double *const *eligibilities, const int64_t *sizes, double g,
                                     const double *factors, int64_t factor_stride, double lr) {
    if (!torchsga_sga_step_supported()) return -1;
    for (int64_t k = 0; k < count; k++)
        step_f64(sizes[k], params[k], traces[k], eligibilities[k], g, factors[k * factor_stride], lr);
    return 0;
}
