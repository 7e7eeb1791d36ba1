/* The fused fast path: crawler model v1 + the paper's learners (SGA, Q-learning, JSJ) and the authors'
 * actor-critic, many steps per call.
 *
 * Every trial is independent, so a group of LANES trials runs all n steps in an inner loop with its
 * weights, traces and state in cache, the trials side by side in vector lanes (GCC / clang vector
 * types); groups are spread over threads (run_parallel). The crawler step (pose, substeps, contact,
 * displacement reward, observation with noise and quantization) is written once, in lanes (the
 * group_* and vcrawler_* functions below), and every kernel steps the crawler with it:
 *   sga_simd_crawler_run  SGA, its update in lanes too;
 *   q_crawler_run         Q-learning, its Boltzmann probabilities in lanes, the table lane by lane;
 *   jsj_crawler_run       JSJ, its action draw in lanes, evaluation and improvement lane by lane;
 *   ac_crawler_run        actor-critic (SGA's actor, a linear TD(lambda) critic), all in lanes.
 * _build.py builds them all for the compiler's default target, with one lane (simd=False), and for
 * AVX2 and AVX-512; every build and lane count gives the same bits.
 *
 * The arithmetic is the general path's (envs/_crawler_core.py, torchsga.optim.SGAOptimizer with the
 * closed-form eligibility e_ij = x_i (y_j - f_j), torchsga.learners.qlearning,
 * torchsga.learners.JSJLearner) with the same operations in the same order, except these, which
 * round differently from libm's (and torch's): exp (the policy's sigmoid, Q-learning's Boltzmann
 * probabilities), log (the polar method's normal draws), sin and cos (the arm's pose, and
 * per-substep rotations of 0.1 rad or more) are vector polynomials (vexp, vlog, vsincos below,
 * within a few units in the last place of libm's); the square root is IEEE, as libm's. A scalar
 * port of the same steps with libm's functions differs from these kernels in those four functions
 * only: rewards and learned values by rounding, and now and then a whole trajectory, where a
 * rounding moves a sensor reading across a cell boundary or a draw across an action's cumulative
 * probability (benchmarks/kernel_bits.py counts such trials in the paper's runs). Random numbers
 * come from a per-trial xoshiro256++ stream, or from caller-supplied draws (tests compare both
 * paths on the same draws).
 *
 * Compiled twice by torchsga/fast/_build.py: REAL=float (suffix _f32) and REAL=double (_f64); all
 * arithmetic and random numbers are in that precision, like the general path's.
 * Trace and weight arithmetic runs with flush-to-zero and denormals-are-zero set for the duration
 * of the call (and restored), so traces of unvisited cells do not decay into slow subnormals.
 *
 * What each part ports (the Python function it mirrors, line for line;
 * tests/integration/test_fast_path.py runs both on the same draws):
 *   vnext, vuniform, vnormal_pair
 *                          per-trial streams in place of the learner's and env's torch.Generator
 *                          (seeded by torchsga.fast.engine._splitmix64); replaced by
 *                          caller-supplied draws [n, K, 6] where given (vcolumn)
 *   vcrawler_move          envs._crawler_core.step_state = move_joints + body_displacement (with
 *                          _tip_xy), the first half of envs._crawler_core.env_step; the early exit
 *                          uses torchsga.fast.engine._contact_bounds
 *   group_observe, group_load, group_store
 *                          envs._crawler_core.observe (normalized_readings, cell_index), the second
 *                          half of env_step; envs.history.HistoryWindow.step (newest block first)
 *   group_record           torchsga.experiment.curve.BinnedCurve.add
 *   sga_simd_crawler_run   torchsga.learners.SGALearner.act / learn:
 *     policy               torchsga.policies.BernoulliPolicy (f = sigmoid of the logits) and
 *                          torchsga.policies.sample (Bernoulli: y = [u < f])
 *     eligibility          e_ij = x_i (y_j - f_j), the gradient of BernoulliPolicy's log_prob
 *                          (torchsga.func._closed gives it in closed form)
 *     running baseline     torchsga.optim._core.running_advantage (mean of earlier rewards only, in
 *                          the parameter's dtype, integer count, 1 / count rounded from double)
 *     trace and update     torchsga.optim._core.sga_direction (D = gamma D + e) and the ascent of
 *                          torchsga.optim.sga._single_tensor_sga (W += lr d); the kernel associates
 *                          the product as (lr (1 - gamma) (r - b)) D, Python as lr (D ((1 - gamma) (r - b))):
 *                          equal up to rounding
 *   vinverse_cdf           torchsga._primitives.categorical_sample
 *   (act >> 1, act & 1)    torchsga._primitives.index_to_bits (envs.Crawler's action indices)
 *   q_values, q_crawler_run
 *                          torchsga.learners.qlearning: BoltzmannSchedule.__call__, boltzmann_probs,
 *                          _BoltzmannQLearner.act / learn, TabularQLearner._q / _add (cells),
 *                          LinearQLearner._q / _add (continuous)
 *   jsj_evaluate           torchsga.learners.JSJLearner._evaluate
 *   jsj_crawler_run        torchsga.learners.JSJLearner.act / learn (its rbar includes r_t)
 *   ac_crawler_run         torchsga.learners.ACLearner.act / learn: the actor as sga_simd_crawler_run's,
 *                          the critic's values (AgentLinear: a sum of the blocks' rows, or
 *                          x0 u0 + x1 u1 + u2, which torch's product may associate otherwise), the TD
 *                          error and both torchsga.optim.TDLambda steps (no bound, no reset)
 */
#if !defined(__GNUC__)
#error "sga_crawler.c needs GCC or clang (vector extensions)"
#endif
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <pthread.h>
#if defined(__SSE__) || defined(__x86_64__)
#include <xmmintrin.h>
#define HAVE_MXCSR 1
#endif

#ifndef REAL
#define REAL double
#endif
#ifndef REAL_BITS  /* 32 or 64: the preprocessor cannot take sizeof(REAL) */
#define REAL_BITS 64
#endif
#ifndef SUFFIX
#define SUFFIX _f64
#endif
#define CAT2(a, b) a##b
#define CAT(a, b) CAT2(a, b)
#define FN(name) CAT(name, SUFFIX)

typedef REAL real;
#define IS_FLOAT (sizeof(REAL) == sizeof(float))
/* libm in the kernel's precision: float kernels use the float functions throughout */
/* libm in the kernel's precision */
#define SQRT(x) (IS_FLOAT ? (real)sqrtf((float)(x)) : (real)sqrt((double)(x)))

typedef struct {
    double joint_x, joint_y, upper_arm, forearm;
    double lo1, hi1, lo2, hi2;
    double motor_low, motor_high, noise_std;
    double contact_theta1;  /* no contact possible along a path whose theta1 stays above this */
    double contact_theta12; /* ... or whose theta1 + theta2 stays above this */
    int64_t substeps;
    int64_t k;               /* cells per joint; 0: continuous input (u1, u2, 1) */
    int64_t obs_dim;         /* the observation's length: hist * (k * k), or 3 */
    int64_t running_baseline;
    int64_t flush_subnormals; /* set FTZ/DAZ for the call (x86); 0 only to show its effect is nil */
    /* Q-learning (section 4.2.2) and JSJ (section 4.2.3); the learners' per-trial hyperparameters are
     * Common's hp_* arrays */
    double temp_offset;
    int64_t n_actions;
    int64_t hist;            /* SGA with cells: a history window of the last hist observations (<= MAX_HIST) */
} Params;

#define MAX_HIST 16

/* Marsaglia's polar method (vnormal_pair) draws pairs until one falls inside the unit circle, at
 * most POLAR_TRIES of them. A working stream accepts a pair with probability pi / 4, so it needs
 * more with probability (1 - pi / 4)^64 < 1e-42, never in practice; a stream in the all-zero state
 * (which xoshiro256++ never leaves: it draws 0 for ever) is rejected every time. Past the bound the
 * pair is (0, 0), a noise-free reading, and the call goes on: no state makes it loop for ever. The
 * engine refuses an all-zero state before it calls a kernel (torchsga.fast.engine), so the bound
 * is a backstop that no run reaches. */
#define POLAR_TRIES 64

#define DEG ((real)(3.141592653589793 / 180.0))

#ifdef HAVE_MXCSR
#define FTZ_ENTER(p) unsigned int saved_csr = _mm_getcsr(); if ((p)->flush_subnormals) _mm_setcsr(saved_csr | 0x8040);
#define FTZ_LEAVE() _mm_setcsr(saved_csr);
#else
#define FTZ_ENTER(p)
#define FTZ_LEAVE()
#endif

/* Threads: run_parallel runs fn over units [0, units) split into `team` contiguous shares (as a
 * static schedule would), share 0 on the calling thread and each other share on a thread of its
 * own, created for the call and joined at its end. A thread that waits for the others sleeps in
 * pthread_join and never spins, so kernels of several processes on a busy machine take turns
 * instead of burning the cores they wait for; the engine calls a kernel for a fraction of a
 * second of work, against some tens of microseconds to start a thread. A share whose thread
 * cannot be started runs on the calling thread. Trials never interact, so the shares change no
 * result. Each thread sets flush-to-zero for itself (FTZ_ENTER) and restores it. */
typedef void (*RangeFn)(void *arg, int64_t begin, int64_t end, int64_t worker);
typedef struct { RangeFn fn; void *arg; const Params *p; int64_t begin, end, worker; } Share;

static void *run_share(void *arg) {
    const Share *sh = (const Share *)arg;
    FTZ_ENTER(sh->p)
    sh->fn(sh->arg, sh->begin, sh->end, sh->worker);
    FTZ_LEAVE()
    return NULL;
}

/* the threads for `units` units of work: 1 below min_units or when one is asked for, else at
 * most one a unit */
static int64_t team_size(int64_t nthreads, int64_t units, int64_t min_units) {
    if (nthreads <= 1 || units < min_units) return 1;
    return nthreads < units ? nthreads : units;
}

static void run_parallel(const Params *p, int64_t team, int64_t units, RangeFn fn, void *arg) {
    Share one;
    Share *shares = team > 1 ? (Share *)malloc((size_t)team * sizeof(Share)) : NULL;
    pthread_t *tids = team > 1 ? (pthread_t *)malloc((size_t)team * sizeof(pthread_t)) : NULL;
    char *started = team > 1 ? (char *)calloc((size_t)team, 1) : NULL;
    if (!shares || !tids || !started) { team = 1; free(shares); free(tids); free(started); shares = &one; tids = NULL; started = NULL; }
    for (int64_t w = 0; w < team; ++w)
        shares[w] = (Share){fn, arg, p, units * w / team, units * (w + 1) / team, w};
    for (int64_t w = 1; w < team; ++w) started[w] = pthread_create(&tids[w], NULL, run_share, &shares[w]) == 0;
    run_share(&shares[0]);
    for (int64_t w = 1; w < team; ++w) {
        if (started[w]) pthread_join(tids[w], NULL);
        else run_share(&shares[w]);
    }
    if (shares != &one) { free(shares); free(tids); free(started); }
}

/* The arguments every kernel shares, in one struct passed by pointer (all per-trial arrays have the
 * trial dimension K first; the layout is the same for both precisions: pointers and int64s):
 *   theta       [K, 2] degrees; body_x [K]; env_steps [K] (in place)
 *   obs         [K, obs_dim]  the current observation in, the last one out
 *   rng         [K, 4] xoshiro256++ states (in place); ignored where draws are given
 *   draws       NULL, or [n, K, 6]: policy u1, u2 (Q and JSJ use u1 only), motor u1, u2, sensor z1, z2
 *   curve_acc   [K] float64: the reward sum of the current curve bin, which holds curve_count steps;
 *               each bin of bin_size steps completed here goes to bins_out [., K] (its sum)
 *   log_acc     [K] float64: reward sums of the logging interval (in place)
 *   rewards     NULL, or [n, K] out: every step's reward
 *   hp_*        [K] float64: trial i's hyperparameters, entry i (a number given for all trials is
 *               expanded to K entries by the engine): SGA reads hp_lr, hp_gamma, hp_baseline (the
 *               constant baseline; read, and zeros, with a running one); Q-learning hp_q_alpha, hp_q_gamma,
 *               hp_temp_numerator (temp = hp_temp_numerator[i] / (temp_offset + step)); JSJ
 *               hp_gamma_t, hp_increment; actor-critic hp_lr (the actor's), hp_critic_lr, hp_gamma,
 *               hp_actor_lambda, hp_critic_lambda. The arrays a kernel does not read may be NULL.
 * Rewards are added to the float64 sums one step at a time, in step order, exactly as
 * torchsga.experiment.BinnedCurve.add does. Each kernel runs n steps of K trials on nthreads threads.
 */
typedef struct {
    real *theta, *body_x;
    int64_t *env_steps;
    real *obs;
    uint64_t *rng;
    const real *draws;
    double *curve_acc;
    int64_t curve_count, bin_size;
    double *bins_out, *log_acc;
    real *rewards;
    const double *hp_lr, *hp_gamma, *hp_baseline, *hp_q_alpha, *hp_q_gamma, *hp_temp_numerator, *hp_gamma_t,
        *hp_increment, *hp_critic_lr, *hp_actor_lambda, *hp_critic_lambda;
} Common;
#define COMMON_ARGS const Common *common

/* ------------------------------------------------------------------------------------------------
 * Lanes: LANES trials side by side, one per lane of GCC / clang vector types, and the vector math.
 *
 * A lane's numbers depend on its own trial only: lane arithmetic never mixes lanes; the polar
 * method's rejection loop advances only the lanes still drawing; a group whose last lanes lie
 * past K fills them with a copy of its first trial and never writes them back. So a trial gets
 * the same bits whatever K is, whichever group or lane it lands in, and whatever the lane count
 * and instruction set (with -ffp-contract=off nothing is fused): trials 0..49 of K = 100 equal
 * K = 50 (tests/unit/fast/test_fast_simd.py).
 * ------------------------------------------------------------------------------------------------ */
#ifndef LANES
#define LANES 8
#endif
#if REAL_BITS == 32
typedef int32_t ireal;
#else
typedef int64_t ireal;
#endif
typedef real vr __attribute__((vector_size(LANES * sizeof(real))));    /* one real per lane */
typedef ireal vi __attribute__((vector_size(LANES * sizeof(real))));   /* masks and small ints, same width */
typedef uint64_t vu __attribute__((vector_size(LANES * 8)));           /* xoshiro state words */
typedef int64_t vl __attribute__((vector_size(LANES * 8)));
typedef double vd __attribute__((vector_size(LANES * 8)));             /* float64 accumulators */

#define VS(x) ((vr){0} + (real)(x))  /* a scalar in every lane */
static inline vr vsel(vi m, vr a, vr b) { return (vr)((m & (vi)a) | (~m & (vi)b)); }
static inline vi visel(vi m, vi a, vi b) { return (m & a) | (~m & b); }
static inline int vany(vi m) {
    ireal acc = 0;
    for (int l = 0; l < LANES; ++l) acc |= m[l];
    return acc != 0;
}
static inline vr vclamp(vr x, real lo, real hi) { return vsel(x < lo, VS(lo), vsel(x > hi, VS(hi), x)); }
/* round to the nearest integer (ties to even), for |x| < 2^(mantissa - 1): the sum's rounding does it */
static inline vr vround(vr x) {
    const vr s = VS(REAL_BITS == 32 ? (real)0x1.8p23 : (real)0x1.8p52);
    return (x + s) - s;  /* kept as written: without -ffast-math the compiler does not reassociate */
}
static inline vi vtoi(vr x) { return __builtin_convertvector(x, vi); }
static inline vr vfromi(vi x) { return __builtin_convertvector(x, vr); }
/* 2^n for integer n in [-(bias - 1), bias] as a real (exponent bits) */
static inline vr vpow2i(vi n) {
#if REAL_BITS == 32
    return (vr)((n + 127) << 23);
#else
    return (vr)((n + 1023) << 52);
#endif
}

static inline vr vsqrt(vr x) {
    vr out;
    for (int l = 0; l < LANES; ++l) out[l] = SQRT(x[l]);
    return out;
}

/* exp: x = n ln2 + r (|r| <= ln2 / 2, Cody-Waite), exp(r) by its Taylor polynomial, times 2^n
 * in two factors (so that a result near overflow or underflow rounds as a product does). */
static inline vr vexp(vr x) {
#if REAL_BITS == 32
    const real lo = -104.0f, hi = 89.0f, l2e = 1.44269504088896341f, c1 = 0.693359375f, c2 = -2.12194440e-4f;
    vr xc = vclamp(x, lo, hi);
    vr nf = vround(xc * l2e);
    vr r = (xc - nf * c1) - nf * c2;
    vr p = VS(1.0f / 5040);
    p = p * r + 1.0f / 720; p = p * r + 1.0f / 120; p = p * r + 1.0f / 24; p = p * r + 1.0f / 6;
    p = p * r + 0.5f; p = p * r + 1.0f; p = p * r + 1.0f;
#else
    const real lo = -746.0, hi = 710.0, l2e = 1.44269504088896338700e+00;
    const real c1 = 6.93147180369123816490e-01, c2 = 1.90821492927058770002e-10;
    vr xc = vclamp(x, lo, hi);
    vr nf = vround(xc * l2e);
    vr r = (xc - nf * c1) - nf * c2;
    vr p = VS(1.0 / 6227020800.0);
    p = p * r + 1.0 / 479001600.0; p = p * r + 1.0 / 39916800.0; p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0; p = p * r + 1.0 / 40320.0; p = p * r + 1.0 / 5040.0; p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0; p = p * r + 1.0 / 24.0; p = p * r + 1.0 / 6.0; p = p * r + 0.5; p = p * r + 1.0;
    p = p * r + 1.0;
#endif
    vi n = vtoi(nf), h = n / 2;
    vr out = (p * vpow2i(n - h)) * vpow2i(h);
    return vsel(x != x, x, out);  /* NaN stays NaN */
}

/* log of x > 0 (normal): x = 2^e m, m in [sqrt(1/2), sqrt(2)), log m = 2 atanh((m - 1) / (m + 1)) */
static inline vr vlog(vr x) {
#if REAL_BITS == 32
    vi bits = (vi)x;
    vi e = ((bits >> 23) & 0xff) - 127;
    vr mnt = (vr)((bits & 0x007fffff) | 0x3f800000);
    const real l2hi = 0.693359375f, l2lo = -2.12194440e-4f;
#else
    vi bits = (vi)x;
    vi e = ((bits >> 52) & 0x7ff) - 1023;
    vr mnt = (vr)((bits & 0x000fffffffffffffLL) | 0x3ff0000000000000LL);
    const real l2hi = 6.93147180369123816490e-01, l2lo = 1.90821492927058770002e-10;
#endif
    vi big = mnt > (real)1.41421356237309504880;
    mnt = vsel(big, mnt * (real)0.5, mnt);
    e = e - big;  /* big is -1 where true */
    vr s = (mnt - 1) / (mnt + 1), z = s * s;
#if REAL_BITS == 32
    vr p = VS(1.0f / 11);
    p = p * z + 1.0f / 9; p = p * z + 1.0f / 7; p = p * z + 1.0f / 5; p = p * z + 1.0f / 3;
#else
    vr p = VS(1.0 / 23);
    p = p * z + 1.0 / 21; p = p * z + 1.0 / 19; p = p * z + 1.0 / 17; p = p * z + 1.0 / 15; p = p * z + 1.0 / 13;
    p = p * z + 1.0 / 11; p = p * z + 1.0 / 9; p = p * z + 1.0 / 7; p = p * z + 1.0 / 5; p = p * z + 1.0 / 3;
#endif
    vr ef = vfromi(e);
    vr logm = (s + s) + (s + s) * (z * p);
    return ef * l2hi + (logm + ef * l2lo);
}

/* sin and cos: x = j pi/2 + r (|r| <= pi/4, three-part Cody-Waite, |x| up to about 1e5), minimax
 * polynomials on r (Cephes sinf / cosf in float32, fdlibm's __kernel_sin / __kernel_cos in
 * float64), then the quadrant's swap and signs. */
static inline void vsincos(vr x, vr *sn, vr *cs) {
    vr j = vround(x * (real)0.63661977236758134308);
#if REAL_BITS == 32
    vr r = ((x - j * 1.5703125f) - j * 4.837512969970703125e-4f) - j * 7.54978995489188216e-8f;
    vr z = r * r;
    vr ps = ((-1.9515295891e-4f * z + 8.3321608736e-3f) * z - 1.6666654611e-1f) * z * r + r;
    vr pc = ((2.443315711809948e-5f * z - 1.388731625493765e-3f) * z + 4.166664568298827e-2f) * z * z - 0.5f * z + 1.0f;
#else
    vr r = ((x - j * 1.57079632673412561417e+00) - j * 6.07710050630396597660e-11) - j * 2.02226624871116645580e-21;
    vr z = r * r;
    vr ps = (((((1.58969099521155010221e-10 * z - 2.50507602534068634195e-08) * z + 2.75573137070700676789e-06) * z
               - 1.98412698298579493134e-04) * z + 8.33333333332248946124e-03) * z - 1.66666666666666324348e-01)
            * z * r + r;
    vr pc = (((((-1.13596475577881948265e-11 * z + 2.08757232129817482790e-09) * z - 2.75573143513906633035e-07) * z
               + 2.48015872894767294178e-05) * z - 1.38888888888741095749e-03) * z + 4.16666666666666019037e-02)
            * z * z + (1.0 - 0.5 * z);
#endif
    vi q = vtoi(j);
    vi swap = (q & 1) != 0;
    vr s = vsel(swap, pc, ps), c = vsel(swap, ps, pc);
    vi neg_s = (q & 2) != 0, neg_c = ((q + 1) & 2) != 0;
    *sn = vsel(neg_s, -s, s);
    *cs = vsel(neg_c, -c, c);
}

/* small_sincos in lanes: the Taylor series where every lane's |x| < 0.1, else vsincos where needed */
static inline void vsmall_sincos(vr x, vr *sn, vr *cs) {
    vr x2 = x * x;
#define R(n) ((real)(1.0 / (n)))
    *sn = x * (1 - x2 * R(6) * (1 - x2 * R(20) * (1 - x2 * R(42) * (1 - x2 * R(72) * (1 - x2 * R(110))))));
    *cs = 1 - x2 * R(2) * (1 - x2 * R(12) * (1 - x2 * R(30) * (1 - x2 * R(56) * (1 - x2 * R(90) * (1 - x2 * R(132))))));
#undef R
    vi big = (x >= (real)0.1) | (x <= (real)-0.1);
    if (vany(big)) {
        vr s2, c2;
        vsincos(x, &s2, &c2);
        *sn = vsel(big, s2, *sn);
        *cs = vsel(big, c2, *cs);
    }
}

static inline vi vmask(vl m) { return __builtin_convertvector(m, vi); }
static inline vl vmask64(vi m) { return __builtin_convertvector(m, vl); }
static inline vu vrotl(vu x, int k) { return (x << k) | (x >> (64 - k)); }
static inline vu vnext(vu *s) {  /* xoshiro256++ in every lane */
    vu result = vrotl(s[0] + s[3], 23) + s[0];
    vu t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = vrotl(s[3], 45);
    return result;
}
/* uniform on [0, 1) with the precision's full mantissa (never rounds up to 1): the top 24 (float) or
 * 53 (double) bits of a draw, times 2^-24 or 2^-53; the integer is exact in the precision, so is its
 * conversion */
static inline vr vuniform(vu *s) {
    vu x = vnext(s);
#if REAL_BITS == 32
    return __builtin_convertvector(__builtin_convertvector(x >> 40, vi), vr) * 0x1.0p-24f;
#else
    vu v = x >> 11;  /* < 2^53: two exact halves by the 2^52 trick */
    const vu magic = (vu){0} + 0x4330000000000000ULL;
    vd hi = (vd)((v >> 26) | magic) - 0x1.0p52, lo = (vd)((v & ((1ULL << 26) - 1)) | magic) - 0x1.0p52;
    return (hi * 0x1.0p26 + lo) * 0x1.0p-53;
#endif
}
/* two standard normal draws by the polar method: each lane draws pairs from its own stream until it
 * accepts one, at most POLAR_TRIES pairs; a lane still drawing after them gets (0, 0) */
static inline void vnormal_pair(vu *s, vr *z0, vr *z1) {
    vr V0 = VS(0), V1 = VS(0), Q = VS(1);
    vi pending = VS(0) == VS(0);
    for (int tries = 0; tries < POLAR_TRIES; ++tries) {
        vu save[4] = {s[0], s[1], s[2], s[3]};
        vr v0 = (real)2 * vuniform(s) - (real)1;
        vr v1 = (real)2 * vuniform(s) - (real)1;
        vr q = v0 * v0 + v1 * v1;
        vi take = pending & (q < (real)1) & (q != (real)0);
        V0 = vsel(take, v0, V0); V1 = vsel(take, v1, V1); Q = vsel(take, q, Q);
        vu keep = (vu)vmask64(~pending);  /* lanes done earlier keep their stream where it was */
        for (int j = 0; j < 4; ++j) s[j] = (keep & save[j]) | (~keep & s[j]);
        pending &= ~take;
        if (!vany(pending)) break;
    }
    vr f = vsqrt((real)-2 * vlog(Q) / Q);
    *z0 = V0 * f;
    *z1 = V1 * f;
}

static inline void vpose_at(vr t1, vr t2, vr *c1, vr *s1, vr *c12, vr *s12) {
    vsincos(t1 * DEG, s1, c1);
    vsincos((t1 + t2) * DEG, s12, c12);
}

/* ------------------------------------------------------------------------------------------------
 * The crawler step, in lanes: a group of LANES trials (structure of arrays), each in its own lane.
 * Branches on data are selects: the contact test of the substeps, the clamps; where a group needs
 * the substep geometry (some lane may touch the ground) all lanes compute it and a lane that
 * cannot touch keeps the reward 0, as the general path's contact bounds imply.
 * ------------------------------------------------------------------------------------------------ */

/* The crawler's constants, in the kernel's precision. */
typedef struct {
    int64_t S, k, m, X0, X;  /* substeps; cells per joint (0: continuous); history blocks, cells a block, obs_dim */
    real ct1, ct12, jx, jy, ua, fa, mlow, mspan, lo1, hi1, lo2, hi2, sd;
} Body;

static inline Body body_of(const Params *p) {
    const int64_t m = p->hist > 0 ? p->hist : 1;
    return (Body){p->substeps, p->k, m, p->obs_dim / m, p->obs_dim, (real)p->contact_theta1, (real)p->contact_theta12,
                  (real)p->joint_x, (real)p->joint_y, (real)p->upper_arm, (real)p->forearm, (real)p->motor_low,
                  (real)(p->motor_high - p->motor_low), (real)p->lo1, (real)p->hi1, (real)p->lo2, (real)p->hi2,
                  (real)p->noise_std};
}

/* A group's crawler, stream and record state. Lanes past K hold a copy of the group's first trial
 * and are never written back. */
typedef struct {
    int64_t i0, nl, idx[LANES];  /* the first trial, the real lanes, each lane's trial */
    vr t1, t2, bx;               /* joint angles (degrees), body position */
    vr x0, x1;                   /* continuous: the normalized readings */
    vi rows[MAX_HIST];           /* cells: block h's one-hot index h X0 + cell, newest first */
    vr c1, s1, c12, s12;         /* the current angles' trigonometry, where valid (all lanes) */
    int valid;
    vd cacc, lacc;               /* the curve bin's and the logging interval's reward sums */
    int64_t ccount, nbin;
    vu s[4];                     /* xoshiro256++ states */
    const real *draws;           /* Common's, copied here: locals that no store through a pointer can change */
    real *rewards;
    double *bins_out;
    int64_t bin_size;
} Group;

/* group g's trials from the arrays */
static inline void group_load(const Body *b, const Common *c, int64_t g, int64_t K, Group *G) {
    G->i0 = g * LANES;
    G->nl = K - G->i0 < LANES ? K - G->i0 : LANES;
    for (int l = 0; l < LANES; ++l) G->idx[l] = G->i0 + (l < G->nl ? l : 0);
    /* filled lane by lane below (zeros first, so that no lane is ever read unset) */
    G->t1 = VS(0); G->t2 = VS(0); G->bx = VS(0); G->x0 = VS(0); G->x1 = VS(0);
    G->c1 = VS(0); G->s1 = VS(0); G->c12 = VS(0); G->s12 = VS(0); G->valid = 0;
    G->cacc = (vd){0}; G->lacc = (vd){0};
    for (int64_t h = 0; h < MAX_HIST; ++h) G->rows[h] = (vi){0};
    uint64_t words[4][LANES];  /* the lanes' xoshiro states, gathered here, then into s */
    for (int l = 0; l < LANES; ++l) {
        const int64_t i = G->idx[l];
        G->t1[l] = c->theta[2 * i]; G->t2[l] = c->theta[2 * i + 1]; G->bx[l] = c->body_x[i];
        G->cacc[l] = c->curve_acc[i]; G->lacc[l] = c->log_acc[i];
        for (int j = 0; j < 4; ++j) words[j][l] = c->rng[4 * i + j];
        const real *o = c->obs + i * b->X;
        if (b->k > 0) {
            for (int64_t h = 0; h < b->m; ++h) {
                G->rows[h][l] = (ireal)(h * b->X0);
                for (int64_t q = 0; q < b->X0; ++q)
                    if (o[h * b->X0 + q] > (real)0.5) { G->rows[h][l] = (ireal)(h * b->X0 + q); break; }
            }
        } else {
            G->x0[l] = o[0]; G->x1[l] = o[1];
        }
    }
    memcpy(G->s, words, sizeof G->s);
    G->ccount = c->curve_count;
    G->nbin = 0;
    G->draws = c->draws; G->rewards = c->rewards; G->bins_out = c->bins_out; G->bin_size = c->bin_size;
}

/* the group's real trials back to the arrays, after n steps */
static inline void group_store(const Body *b, const Common *c, const Group *G, int64_t n) {
    for (int64_t l = 0; l < G->nl; ++l) {
        const int64_t i = G->i0 + l;
        c->theta[2 * i] = G->t1[l]; c->theta[2 * i + 1] = G->t2[l]; c->body_x[i] = G->bx[l];
        c->env_steps[i] += n;
        c->curve_acc[i] = G->cacc[l]; c->log_acc[i] = G->lacc[l];
        for (int j = 0; j < 4; ++j) c->rng[4 * i + j] = G->s[j][l];
        real *o = c->obs + i * b->X;
        if (b->k > 0) { memset(o, 0, sizeof(real) * b->X); for (int64_t h = 0; h < b->m; ++h) o[G->rows[h][l]] = 1; }
        else { o[0] = G->x0[l]; o[1] = G->x1[l]; o[2] = 1; }
    }
}

/* column j of step t's caller-supplied draws [n, K, 6], in lanes */
static inline vr vcolumn(const real *draws, int64_t t, int64_t K, const Group *G, int j) {
    vr v;
    for (int l = 0; l < LANES; ++l) v[l] = draws[(t * K + G->idx[l]) * 6 + j];
    return v;
}

/* One crawler transition for motor bits (y0, y1) and motor draws (mu0, mu1): the angles move and
 * clip, the body slides; returns the reward (the body's displacement). */
static inline vr vcrawler_move(const Body *b, Group *G, vr y0, vr y1, vr mu0, vr mu1) {
    const vr t1 = G->t1, t2 = G->t2;
    vr n1 = vclamp(t1 + ((real)2 * y0 - (real)1) * (b->mlow + b->mspan * mu0), b->lo1, b->hi1);
    vr n2 = vclamp(t2 + ((real)2 * y1 - (real)1) * (b->mlow + b->mspan * mu1), b->lo2, b->hi2);
    /* both bounds hold along the whole (linear) path when they hold at its ends: the tip cannot reach y = 0 */
    vi free_ = ((t1 > b->ct1) & (n1 > b->ct1)) | ((t1 + t2 > b->ct12) & (n1 + n2 > b->ct12));
    vr r = VS(0);
    if (vany(~free_)) {  /* the displacement, for every lane; those that cannot touch keep 0 */
        const int64_t S = b->S;
        const real jx = b->jx, jy = b->jy, ua = b->ua, fa = b->fa;
        vr c1 = G->c1, s1 = G->s1, c12 = G->c12, s12 = G->s12;
        if (!G->valid) vpose_at(t1, t2, &c1, &s1, &c12, &s12);
        vr sd1, cd1, sd12, cd12;
        vsmall_sincos((n1 - t1) * DEG / (real)S, &sd1, &cd1);
        vsmall_sincos(((n1 + n2) - (t1 + t2)) * DEG / (real)S, &sd12, &cd12);
        vr tx = jx + ua * c1 + fa * c12;
        vr ty = jy + ua * s1 + fa * s12;
        vr dx = VS(0);
        for (int64_t i = 1; i <= S; ++i) {
            if (i == S) { /* the last point is exactly the new pose, as in the general path */
                vpose_at(n1, n2, &c1, &s1, &c12, &s12);
            } else {       /* rotate by the per-substep increment */
                vr c = c1 * cd1 - s1 * sd1; s1 = s1 * cd1 + c1 * sd1; c1 = c;
                c = c12 * cd12 - s12 * sd12; s12 = s12 * cd12 + c12 * sd12; c12 = c;
            }
            vr tx2 = jx + ua * c1 + fa * c12;
            vr ty2 = jy + ua * s1 + fa * s12;
            dx -= vsel((ty <= 0) & (ty2 <= 0), tx2 - tx, VS(0));
            tx = tx2; ty = ty2;
        }
        r = vsel(free_, VS(0), dx);
        G->c1 = c1; G->s1 = s1; G->c12 = c12; G->s12 = s12;
        G->valid = 1;
    } else {
        G->valid = 0;
    }
    G->t1 = n1; G->t2 = n2; G->bx += r;
    return r;
}

/* Step t's rewards into the float64 sums, in step order (as BinnedCurve.add does), and out. */
static inline void group_record(Group *G, vr r, int64_t t, int64_t K) {
    if (G->rewards) for (int64_t l = 0; l < G->nl; ++l) G->rewards[t * K + G->i0 + l] = r[l];
    vd rd = __builtin_convertvector(r, vd);
    G->cacc += rd; G->lacc += rd;
    if (++G->ccount == G->bin_size) {
        for (int64_t l = 0; l < G->nl; ++l) G->bins_out[G->nbin * K + G->i0 + l] = G->cacc[l];
        ++G->nbin; G->cacc = (vd){0}; G->ccount = 0;
    }
}

/* The observation of the current angles through sensor draws (step t's, or the streams' normal
 * pair): the cell, pushed on the history's newest block (grid), or the normalized readings. */
static inline void group_observe(const Body *b, Group *G, int64_t t, int64_t K) {
    vr z0, z1;
    if (G->draws) { z0 = vcolumn(G->draws, t, K, G, 4); z1 = vcolumn(G->draws, t, K, G, 5); }
    else vnormal_pair(G->s, &z0, &z1);
    vr u0 = vclamp((G->t1 + b->sd * z0 - b->lo1) / (b->hi1 - b->lo1), 0, 1);
    vr u1 = vclamp((G->t2 + b->sd * z1 - b->lo2) / (b->hi2 - b->lo2), 0, 1);
    const int64_t k = b->k;
    if (k > 0) {
        const ireal km1 = (ireal)(k - 1);
        vi a0 = vtoi((real)k * u0), a1 = vtoi((real)k * u1);  /* u >= 0: floor */
        a0 = visel(a0 > km1, (vi){0} + km1, a0);
        a1 = visel(a1 > km1, (vi){0} + km1, a1);
        for (int64_t h = b->m - 1; h > 0; --h) G->rows[h] = G->rows[h - 1] + (ireal)b->X0;
        G->rows[0] = a0 * (ireal)k + a1;
    } else {
        G->x0 = u0; G->x1 = u1;
    }
}

/* The policy and motor draws of step t: columns 0..3 of the caller's draws, or the next nu uniforms
 * of each lane's stream (SGA: policy u1, u2, motor u1, u2; Q-learning and JSJ: policy u, motor u1, u2,
 * drawn in that order). */
static inline void step_draws(Group *G, int64_t t, int64_t K, int nu, vr *pu0, vr *pu1, vr *mu0, vr *mu1) {
    if (G->draws) {
        *pu0 = vcolumn(G->draws, t, K, G, 0);
        *pu1 = nu == 4 ? vcolumn(G->draws, t, K, G, 1) : VS(0);
        *mu0 = vcolumn(G->draws, t, K, G, 2);
        *mu1 = vcolumn(G->draws, t, K, G, 3);
    } else {
        *pu0 = vuniform(G->s);
        *pu1 = nu == 4 ? vuniform(G->s) : VS(0);
        *mu0 = vuniform(G->s);
        *mu1 = vuniform(G->s);
    }
}

/* The paper's Bernoulli policy on a group's lane-interleaved weights wl [2X][LANES] (SGA's policy,
 * ac's actor): f_j = sigmoid(sum_i x_i w_ij) over the m one-hot blocks of the cells (k > 0) or
 * (x0, x1, 1) with continuous input, and y_j = [u_j < f_j]. */
static inline void vbernoulli_policy(const Group *G, const vr *wl, int64_t k, int64_t m, vr pu0, vr pu1,
                                     vr *f0, vr *f1, vr *y0, vr *y1) {
    vr l0, l1;
    if (k > 0) {
        for (int l = 0; l < LANES; ++l) {
            real a0 = wl[2 * G->rows[0][l]][l], a1 = wl[2 * G->rows[0][l] + 1][l];
            for (int64_t h = 1; h < m; ++h) {
                a0 += wl[2 * G->rows[h][l]][l]; a1 += wl[2 * G->rows[h][l] + 1][l];
            }
            l0[l] = a0; l1[l] = a1;
        }
    } else {
        l0 = G->x0 * wl[0] + G->x1 * wl[2] + wl[4];
        l1 = G->x0 * wl[1] + G->x1 * wl[3] + wl[5];
    }
    *f0 = (real)1 / ((real)1 + vexp(-l0));
    *f1 = (real)1 / ((real)1 + vexp(-l1));
    *y0 = vsel(pu0 < *f0, VS(1), VS(0));
    *y1 = vsel(pu1 < *f1, VS(1), VS(0));
}

/* SGA (Figure 8) with the paper's Bernoulli policy, on groups of LANES trials spread over threads.
 *   W, D        [K, obs_dim, 2]  weights and traces (in place)
 *   reward_mean [K] running baseline (used if p->running_baseline); reward_count: earlier steps
 * With cells and p->hist = m > 1 the observation is m one-hot blocks, newest first (a history
 * window, envs.history.HistoryWindow); the logits add one weight row per block. The weights and
 * traces of a group are copied into lane-interleaved buffers [2X][LANES] for the call and back at
 * its end. Returns 0, or -1 where the lane buffers could not be allocated (before anything is
 * changed). */
typedef struct {
    const Params *p;
    int64_t K, n;
    real *W, *D, *reward_mean;
    int64_t reward_count;
    const Common *common;
    vr *buffers;  /* each worker's lane buffers, weights and traces [2X][LANES] */
} SgaJob;

/* groups [g_begin, g_end) of LANES trials each, on worker `worker`'s lane buffers */
static void sga_groups(void *arg, int64_t g_begin, int64_t g_end, int64_t worker) {
    const SgaJob *job = (const SgaJob *)arg;
    const Params *p = job->p;
    const int64_t K = job->K, n = job->n, reward_count = job->reward_count;
    real *W = job->W, *D = job->D, *reward_mean = job->reward_mean;
    const Common *common = job->common;
    const Body B = body_of(p);
    const int64_t X = B.X, k = B.k, m = B.m, X0 = B.X0, Q2 = 2 * X;
    const double *hp_lr = common->hp_lr, *hp_gamma = common->hp_gamma, *hp_baseline = common->hp_baseline;
    const int running = p->running_baseline != 0;
    vr *wl = job->buffers + worker * 2 * Q2, *dl = wl + Q2;
    for (int64_t g = g_begin; g < g_end; ++g) {
        Group G;
        group_load(&B, common, g, K, &G);
        vr mean = VS(0), gam = VS(0), scale = VS(0), b = VS(0);
        for (int l = 0; l < LANES; ++l) {
            const int64_t i = G.idx[l];
            mean[l] = reward_mean[i];
            gam[l] = (real)hp_gamma[i];
            scale[l] = (real)(hp_lr[i] * (1.0 - hp_gamma[i]));
            b[l] = running ? (real)0 : (real)hp_baseline[i];
            const real *w = W + i * Q2, *d = D + i * Q2;
            for (int64_t q = 0; q < Q2; ++q) { wl[q][l] = w[q]; dl[q][l] = d[q]; }
        }
        for (int64_t t = 0; t < n; ++t) {
            vr pu0, pu1, mu0, mu1;
            step_draws(&G, t, K, 4, &pu0, &pu1, &mu0, &mu1);
            /* policy: f_j = sigmoid(sum_i x_i w_ij), y_j = [u_j < f_j] */
            vr f0, f1, y0, y1;
            vbernoulli_policy(&G, wl, k, m, pu0, pu1, &f0, &f1, &y0, &y1);
            vr r = vcrawler_move(&B, &G, y0, y1, mu0, mu1);
            /* update: W += lr (1 - gamma) (r - b) D */
            vr base = b;
            if (running) {
                base = mean;
                mean += (r - mean) * (real)(1.0 / (double)(reward_count + t + 1));
            }
            vr c = scale * (r - base);
            vr e0 = y0 - f0, e1 = y1 - f1;
            if (k > 0) {  /* D = gamma D + e (e nonzero in each block's row), W += c D */
                const vr nz = VS(-0.0);  /* x + -0 is x for every x */
                for (int64_t h = 0; h < m; ++h) {
                    const vi row = G.rows[h];
                    for (int64_t q = h * X0; q < (h + 1) * X0; ++q) {
                        vi hit = row == (ireal)q;
                        vr d0 = dl[2 * q] * gam + vsel(hit, e0, nz), d1 = dl[2 * q + 1] * gam + vsel(hit, e1, nz);
                        dl[2 * q] = d0; dl[2 * q + 1] = d1;
                        wl[2 * q] += c * d0; wl[2 * q + 1] += c * d1;
                    }
                }
            } else {
                vr e[6] = {G.x0 * e0, G.x0 * e1, G.x1 * e0, G.x1 * e1, e0, e1};
                for (int q = 0; q < 6; ++q) { dl[q] = dl[q] * gam + e[q]; wl[q] += c * dl[q]; }
            }
            group_record(&G, r, t, K);
            group_observe(&B, &G, t, K);
        }
        group_store(&B, common, &G, n);
        for (int64_t l = 0; l < G.nl; ++l) {  /* the group's real trials' learner back to the arrays */
            const int64_t i = G.i0 + l;
            reward_mean[i] = mean[l];
            real *w = W + i * Q2, *d = D + i * Q2;
            for (int64_t q = 0; q < Q2; ++q) { w[q] = wl[q][l]; d[q] = dl[q][l]; }
        }
    }
}

int64_t FN(sga_simd_crawler_run)(const Params *p, int64_t K, int64_t n, int64_t nthreads, real *W, real *D,
                                 real *reward_mean, int64_t reward_count, COMMON_ARGS) {
    const int64_t G = (K + LANES - 1) / LANES, Q2 = 2 * p->obs_dim;
    const int64_t team = team_size(nthreads, G, 4);
    /* the lane buffers, allocated before anything changes */
    char *mem = (char *)malloc((size_t)team * (size_t)(2 * Q2) * sizeof(vr) + 64);
    if (!mem) return -1;
    SgaJob job = {p, K, n, W, D, reward_mean, reward_count, common,
                  (vr *)(((uintptr_t)mem + 63) & ~(uintptr_t)63)};  /* 64-byte aligned */
    run_parallel(p, team, G, sga_groups, &job);
    free(mem);
    return 0;
}

/* Actor-critic with eligibility traces (Kimura & Kobayashi 1998): the paper's Bernoulli actor and a
 * linear TD(lambda) critic v(x) = x . u on the same input, both stepped by the critic's TD error, on
 * groups of LANES trials spread over threads (torchsga.learners.ACLearner.act / learn, each
 * optimizer a torchsga.optim.TDLambda without a bound):
 *   delta = (r + gamma v(x')) - v(x)        both values from the critic before it moves
 *   z^u = (gamma lambda_c) z^u + x,   u += z^u (alpha_c delta)
 *   z^W = (gamma lambda_a) z^W + e,   W += z^W (alpha_a delta)    e_ij = x_i (y_j - f_j)
 * with gamma lambda and alpha delta formed in float64 and rounded to the precision, as TDLambda
 * forms them. The continuing crawler never ends an episode: no trace is reset.
 *   W, ZW       [K, obs_dim, 2]  actor weights and trace (in place)
 *   U, ZU       [K, obs_dim]     critic weights and trace (in place)
 *   delta_out   [K]              the last step's TD error
 * Per-trial settings: hp_lr (alpha_a), hp_critic_lr (alpha_c), hp_gamma, hp_actor_lambda,
 * hp_critic_lambda. History windows of cells as in SGA. Returns 0, or -1 where the lane buffers
 * could not be allocated (before anything is changed). */
typedef struct {
    const Params *p;
    int64_t K, n;
    real *W, *ZW, *U, *ZU, *delta_out;
    const Common *common;
    vr *buffers;  /* each worker's lane buffers: W, ZW [2X][LANES], U, ZU [X][LANES] */
} AcJob;

/* the critic's value in lanes: the sum of the blocks' rows (cells) or x0 u0 + x1 u1 + u2 */
static inline vr ac_value(const vr *ul, const vi *rows, int64_t k, int64_t m, vr x0, vr x1) {
    if (k > 0) {
        vr v = VS(0);
        for (int l = 0; l < LANES; ++l) {
            real a = ul[rows[0][l]][l];
            for (int64_t h = 1; h < m; ++h) a += ul[rows[h][l]][l];
            v[l] = a;
        }
        return v;
    }
    return x0 * ul[0] + x1 * ul[1] + ul[2];
}

static void ac_groups(void *arg, int64_t g_begin, int64_t g_end, int64_t worker) {
    const AcJob *job = (const AcJob *)arg;
    const Params *p = job->p;
    const int64_t K = job->K, n = job->n;
    const Common *common = job->common;
    const Body B = body_of(p);
    const int64_t X = B.X, k = B.k, m = B.m, X0 = B.X0, Q2 = 2 * X;
    vr *wl = job->buffers + worker * (2 * Q2 + 2 * X), *zl = wl + Q2, *ul = zl + Q2, *zul = ul + X;
    for (int64_t g = g_begin; g < g_end; ++g) {
        Group G;
        group_load(&B, common, g, K, &G);
        vr gam = VS(0), da = VS(0), dc = VS(0), delta = VS(0);
        vd alr = (vd){0}, clr = (vd){0};
        for (int l = 0; l < LANES; ++l) {
            const int64_t i = G.idx[l];
            gam[l] = (real)common->hp_gamma[i];
            da[l] = (real)(common->hp_gamma[i] * common->hp_actor_lambda[i]);
            dc[l] = (real)(common->hp_gamma[i] * common->hp_critic_lambda[i]);
            alr[l] = common->hp_lr[i];
            clr[l] = common->hp_critic_lr[i];
            const real *w = job->W + i * Q2, *z = job->ZW + i * Q2, *u = job->U + i * X, *zu = job->ZU + i * X;
            for (int64_t q = 0; q < Q2; ++q) { wl[q][l] = w[q]; zl[q][l] = z[q]; }
            for (int64_t q = 0; q < X; ++q) { ul[q][l] = u[q]; zul[q][l] = zu[q]; }
        }
        for (int64_t t = 0; t < n; ++t) {
            vr pu0, pu1, mu0, mu1;
            step_draws(&G, t, K, 4, &pu0, &pu1, &mu0, &mu1);
            /* the actor: SGA's policy */
            vr f0, f1, y0, y1;
            vbernoulli_policy(&G, wl, k, m, pu0, pu1, &f0, &f1, &y0, &y1);
            /* x_t, kept for the traces, and its value */
            vi rows[MAX_HIST];
            for (int64_t h = 0; h < m; ++h) rows[h] = G.rows[h];
            const vr x0 = G.x0, x1 = G.x1;
            const vr v = ac_value(ul, rows, k, m, x0, x1);
            vr r = vcrawler_move(&B, &G, y0, y1, mu0, mu1);
            group_record(&G, r, t, K);
            group_observe(&B, &G, t, K);
            const vr v_next = ac_value(ul, G.rows, k, m, G.x0, G.x1);
            delta = (r + gam * v_next) - v;
            const vd d64 = __builtin_convertvector(delta, vd);
            const vr ca = __builtin_convertvector(alr * d64, vr), cc = __builtin_convertvector(clr * d64, vr);
            const vr e0 = y0 - f0, e1 = y1 - f1;
            if (k > 0) {  /* traces decay everywhere and gain the gradient in each block's row */
                const vr nz = VS(-0.0);  /* x + -0 is x for every x */
                for (int64_t h = 0; h < m; ++h) {
                    const vi row = rows[h];
                    for (int64_t q = h * X0; q < (h + 1) * X0; ++q) {
                        vi hit = row == (ireal)q;
                        vr zu = zul[q] * dc + vsel(hit, VS(1), nz);
                        zul[q] = zu; ul[q] += zu * cc;
                        vr z0 = zl[2 * q] * da + vsel(hit, e0, nz), z1 = zl[2 * q + 1] * da + vsel(hit, e1, nz);
                        zl[2 * q] = z0; zl[2 * q + 1] = z1;
                        wl[2 * q] += z0 * ca; wl[2 * q + 1] += z1 * ca;
                    }
                }
            } else {
                vr xs[3] = {x0, x1, VS(1)};
                for (int q = 0; q < 3; ++q) { zul[q] = zul[q] * dc + xs[q]; ul[q] += zul[q] * cc; }
                vr e[6] = {x0 * e0, x0 * e1, x1 * e0, x1 * e1, e0, e1};
                for (int q = 0; q < 6; ++q) { zl[q] = zl[q] * da + e[q]; wl[q] += zl[q] * ca; }
            }
        }
        group_store(&B, common, &G, n);
        for (int64_t l = 0; l < G.nl; ++l) {  /* the group's real trials' learner back to the arrays */
            const int64_t i = G.i0 + l;
            if (n > 0) job->delta_out[i] = delta[l];
            real *w = job->W + i * Q2, *z = job->ZW + i * Q2, *u = job->U + i * X, *zu = job->ZU + i * X;
            for (int64_t q = 0; q < Q2; ++q) { w[q] = wl[q][l]; z[q] = zl[q][l]; }
            for (int64_t q = 0; q < X; ++q) { u[q] = ul[q][l]; zu[q] = zul[q][l]; }
        }
    }
}

int64_t FN(ac_crawler_run)(const Params *p, int64_t K, int64_t n, int64_t nthreads, real *W, real *ZW, real *U,
                           real *ZU, real *delta_out, COMMON_ARGS) {
    const int64_t G = (K + LANES - 1) / LANES, X = p->obs_dim;
    const int64_t team = team_size(nthreads, G, 4);
    char *mem = (char *)malloc((size_t)team * (size_t)(6 * X) * sizeof(vr) + 64);
    if (!mem) return -1;
    AcJob job = {p, K, n, W, ZW, U, ZU, delta_out, common, (vr *)(((uintptr_t)mem + 63) & ~(uintptr_t)63)};
    run_parallel(p, team, G, ac_groups, &job);
    free(mem);
    return 0;
}

/* the lanes of this build: every kernel in it runs groups of LANES trials */
int64_t FN(torchsga_lanes)(void) { return LANES; }

/* An action index in every lane from probabilities [A] (in lanes) by inverse CDF:
 * #{j : u >= p_0 + ... + p_j}, at most A - 1. */
static inline vi vinverse_cdf(const vr *probs, int64_t A, vr u) {
    vr c = VS(0);
    vi a = (vi){0};
    for (int64_t j = 0; j < A; ++j) { c += probs[j]; a -= u >= c; }  /* a true comparison is -1 */
    const vi last = (vi){0} + (ireal)(A - 1);
    return visel(a < last, a, last);
}

/* the crawler's action bits of action indices (envs.Crawler: act >> 1, act & 1) */
static inline void action_bits(vi act, vr *y0, vr *y1) { *y0 = vfromi(act >> 1); *y1 = vfromi(act & 1); }

#define MAX_ACTIONS 16  /* the engine runs 4 (the crawler's) */

/* Q(a, X) for every action into out[A], tabular (k > 0: row `cell`) or linear (x0, x1, 1); returns the max. */
static inline real q_values(const real *tab, int64_t k, int64_t cell, real x0, real x1, int64_t A, real *out) {
    real m = -INFINITY;
    for (int64_t a = 0; a < A; ++a) {
        out[a] = k > 0 ? tab[cell * A + a] : x0 * tab[a] + x1 * tab[A + a] + tab[2 * A + a];
        if (out[a] > m) m = out[a];
    }
    return m;
}

/* One-step Q-learning with Boltzmann exploration (section 4.2.2), tabular (cells: table [K, X, A]) or
 * linear (continuous: table [K, 3, A], Q(a, X) = sum_i x_i w_ia); step0 = learn calls so far. The
 * crawler and the Boltzmann probabilities run in lanes, the table's reads and updates lane by lane. */
typedef struct { const Params *p; int64_t K, n; real *table; int64_t step0; const Common *common; } QJob;

static void q_groups(void *arg, int64_t g_begin, int64_t g_end, int64_t worker) {
    const QJob *job = (const QJob *)arg;
    const Params *p = job->p;
    const int64_t K = job->K, n = job->n, step0 = job->step0;
    const Common *common = job->common;
    (void)worker;
    const Body B = body_of(p);
    const int64_t X = B.X, A = p->n_actions, k = B.k;
    for (int64_t g = g_begin; g < g_end; ++g) {
        Group G;
        group_load(&B, common, g, K, &G);
        real alpha[LANES], qg[LANES], *tab[LANES];
        double numerator[LANES];
        for (int l = 0; l < LANES; ++l) {
            const int64_t i = G.idx[l];
            alpha[l] = (real)common->hp_q_alpha[i];
            qg[l] = (real)common->hp_q_gamma[i];
            numerator[l] = common->hp_temp_numerator[i];
            tab[l] = job->table + i * X * A;
        }
        for (int64_t t = 0; t < n; ++t) {
            vr u, unused, mu0, mu1;
            step_draws(&G, t, K, 3, &u, &unused, &mu0, &mu1);
            const vr fx0 = G.x0, fx1 = G.x1;  /* X_t: its features (continuous) and cells */
            const vi cx = G.rows[0];
            vr temp = VS(1), m = VS(0), qx[MAX_ACTIONS], probs[MAX_ACTIONS];
            for (int64_t a = 0; a < A; ++a) qx[a] = VS(0);
            for (int l = 0; l < LANES; ++l) {
                real q[MAX_ACTIONS];
                m[l] = q_values(tab[l], k, cx[l], fx0[l], fx1[l], A, q);
                for (int64_t a = 0; a < A; ++a) qx[a][l] = q[a];
                temp[l] = (real)(numerator[l] / (p->temp_offset + (double)(step0 + t)));
            }
            vr sum = VS(0);
            for (int64_t a = 0; a < A; ++a) { probs[a] = vexp((qx[a] - m) / temp); sum += probs[a]; }
            for (int64_t a = 0; a < A; ++a) probs[a] = probs[a] / sum;
            const vi act = vinverse_cdf(probs, A, u);
            vr y0, y1;
            action_bits(act, &y0, &y1);
            const vr r = vcrawler_move(&B, &G, y0, y1, mu0, mu1);
            group_record(&G, r, t, K);
            group_observe(&B, &G, t, K);
            for (int64_t l = 0; l < G.nl; ++l) {  /* learn: the real lanes' tables */
                real q[MAX_ACTIONS];
                const real next_max = q_values(tab[l], k, G.rows[0][l], G.x0[l], G.x1[l], A, q);
                const int64_t a = act[l];
                real step = ((r[l] + qg[l] * next_max) - qx[a][l]) * alpha[l];  /* alpha (r + gamma max Q' - Q) */
                if (k > 0) tab[l][cx[l] * A + a] += step;
                else { tab[l][a] += step * fx0[l]; tab[l][A + a] += step * fx1[l]; tab[l][2 * A + a] += step; }
            }
        }
        group_store(&B, common, &G, n);
    }
}

void FN(q_crawler_run)(const Params *p, int64_t K, int64_t n, int64_t nthreads, real *table, int64_t step0,
                       COMMON_ARGS) {
    QJob job = {p, K, n, table, step0, common};
    const int64_t G = (K + LANES - 1) / LANES;
    run_parallel(p, team_size(nthreads, G, (32 + LANES - 1) / LANES), G, q_groups, &job);
}

/* One branch pair of JSJ's evaluation on N entries (section 4.2.3), visited entry j. */
static inline void jsj_evaluate(int64_t *kc, real *beta, real *est, int64_t N, int64_t j, real delta, real g) {
    kc[j] += 1;
    real c = (real)1 / (real)kc[j], keep = (real)1 - c, prev = est[j];
    for (int64_t q = 0; q < N; ++q) { beta[q] *= g; est[q] += beta[q] * delta; }
    beta[j] = beta[j] * keep + c;
    est[j] = prev * keep + beta[j] * delta;
}

/* The JSJ method (section 4.2.3): Monte-Carlo evaluation of Q(X, a) and V(X), improvement at X_t.
 * Arrays [K, X, A] (k_xa int64, beta_xa, q, weights) and [K, X] (k_x int64, beta_x, v); reward_mean
 * [K]; step0 = learn calls so far. The crawler and the action draw run in lanes, the learner lane
 * by lane. */
typedef struct {
    const Params *p;
    int64_t K, n;
    int64_t *k_xa, *k_x;
    real *beta_xa, *beta_x, *q, *v, *weights, *reward_mean;
    int64_t step0;
    const Common *common;
} JsjJob;

static void jsj_groups(void *arg, int64_t g_begin, int64_t g_end, int64_t worker) {
    const JsjJob *job = (const JsjJob *)arg;
    const Params *p = job->p;
    const int64_t K = job->K, n = job->n, step0 = job->step0;
    const Common *common = job->common;
    (void)worker;
    const Body B = body_of(p);
    const int64_t X = B.X, A = p->n_actions;
    for (int64_t g = g_begin; g < g_end; ++g) {
        Group G;
        group_load(&B, common, g, K, &G);
        real gt[LANES], inc[LANES], mean[LANES];
        for (int l = 0; l < LANES; ++l) {
            const int64_t i = G.idx[l];
            gt[l] = (real)common->hp_gamma_t[i];
            inc[l] = (real)common->hp_increment[i];
            mean[l] = job->reward_mean[i];
        }
        for (int64_t t = 0; t < n; ++t) {
            vr u, unused, mu0, mu1;
            step_draws(&G, t, K, 3, &u, &unused, &mu0, &mu1);
            const vi cx = G.rows[0];  /* X_t's cell */
            vr probs[MAX_ACTIONS];
            for (int64_t a = 0; a < A; ++a) {
                probs[a] = VS(0);
                for (int l = 0; l < LANES; ++l) probs[a][l] = job->weights[(G.idx[l] * X + cx[l]) * A + a];
            }
            const vi act = vinverse_cdf(probs, A, u);
            vr y0, y1;
            action_bits(act, &y0, &y1);
            const vr r = vcrawler_move(&B, &G, y0, y1, mu0, mu1);
            group_record(&G, r, t, K);
            for (int64_t l = 0; l < G.nl; ++l) {  /* learn: the real lanes' tables */
                const int64_t i = G.i0 + l, c = cx[l], a = act[l];
                int64_t *kxa = job->k_xa + i * X * A, *kx = job->k_x + i * X;
                real *bxa = job->beta_xa + i * X * A, *bxx = job->beta_x + i * X, *qq = job->q + i * X * A;
                real *vv = job->v + i * X, *row = job->weights + (i * X + c) * A;
                mean[l] += (r[l] - mean[l]) * (real)(1.0 / (double)(step0 + t + 1));  /* rbar over r_0..r_t */
                const real delta = r[l] - mean[l];
                jsj_evaluate(kxa, bxa, qq, X * A, c * A + a, delta, gt[l]);
                jsj_evaluate(kx, bxx, vv, X, c, delta, gt[l]);
                /* improvement at X_t: the first argmax of Q(X_t, a) - V(X_t) gains inc, the row renormalizes */
                int64_t best = 0;
                real bestv = qq[c * A] - vv[c];
                for (int64_t b = 1; b < A; ++b) {
                    real adv = qq[c * A + b] - vv[c];
                    if (adv > bestv) { bestv = adv; best = b; }
                }
                row[best] += inc[l];
                real sum = 0;
                for (int64_t b = 0; b < A; ++b) sum += row[b];
                for (int64_t b = 0; b < A; ++b) row[b] /= sum;
            }
            group_observe(&B, &G, t, K);
        }
        for (int64_t l = 0; l < G.nl; ++l) job->reward_mean[G.i0 + l] = mean[l];
        group_store(&B, common, &G, n);
    }
}

void FN(jsj_crawler_run)(const Params *p, int64_t K, int64_t n, int64_t nthreads, int64_t *k_xa, int64_t *k_x,
                         real *beta_xa, real *beta_x, real *q, real *v, real *weights, real *reward_mean,
                         int64_t step0, COMMON_ARGS) {
    JsjJob job = {p, K, n, k_xa, k_x, beta_xa, beta_x, q, v, weights, reward_mean, step0, common};
    const int64_t G = (K + LANES - 1) / LANES;
    run_parallel(p, team_size(nthreads, G, (32 + LANES - 1) / LANES), G, jsj_groups, &job);
}

#ifndef SIMD_ONLY /* once per precision: the CPU probe, the struct layouts, the build key */
/* The widest SIMD build this CPU runs: 2 AVX-512 (F, DQ, VL, BW), 1 AVX2, 0 neither (or not x86). */
int64_t FN(torchsga_simd_isa)(void) {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl") &&
        __builtin_cpu_supports("avx512bw"))
        return 2;
    if (__builtin_cpu_supports("avx2")) return 1;
#endif
    return 0;
}

/* The layouts of Params and Common, exported so that torchsga/fast/engine.py builds its ctypes
 * structs from them when it loads the kernel: each field's name, offset, size and kind ('f' a
 * floating number, 'i' an integer, 'p' a pointer), in declaration order. A field added to a struct
 * but not to its list below stops the compile (the listed sizes must add up to the struct's size:
 * these structs hold only 8-byte members, so they have no padding). */
#include <stddef.h>

#define PARAMS_FIELDS(F)                                                                    \
    F(Params, joint_x) F(Params, joint_y) F(Params, upper_arm) F(Params, forearm)           \
    F(Params, lo1) F(Params, hi1) F(Params, lo2) F(Params, hi2)                             \
    F(Params, motor_low) F(Params, motor_high) F(Params, noise_std)                         \
    F(Params, contact_theta1) F(Params, contact_theta12) F(Params, substeps) F(Params, k)   \
    F(Params, obs_dim) F(Params, running_baseline) F(Params, flush_subnormals)               \
    F(Params, temp_offset) F(Params, n_actions) F(Params, hist)
#define COMMON_FIELDS(F)                                                                    \
    F(Common, theta) F(Common, body_x) F(Common, env_steps) F(Common, obs) F(Common, rng)   \
    F(Common, draws) F(Common, curve_acc) F(Common, curve_count) F(Common, bin_size)        \
    F(Common, bins_out) F(Common, log_acc) F(Common, rewards) F(Common, hp_lr)              \
    F(Common, hp_gamma) F(Common, hp_baseline) F(Common, hp_q_alpha) F(Common, hp_q_gamma)  \
    F(Common, hp_temp_numerator) F(Common, hp_gamma_t) F(Common, hp_increment)               \
    F(Common, hp_critic_lr) F(Common, hp_actor_lambda) F(Common, hp_critic_lambda)

typedef struct { const char *name; int64_t offset, size, kind; } FieldLayout;
/* GCC's and clang's type classes: 5 a pointer, 8 a real number (anything else here is an integer) */
#define FIELD_KIND(S, f) (__builtin_classify_type(((S *)0)->f) == 5 ? 'p' : __builtin_classify_type(((S *)0)->f) == 8 ? 'f' : 'i')
#define FIELD_SIZE(S, f) + sizeof(((S *)0)->f)
#define FIELD_LAYOUT(S, f) {#f, (int64_t)offsetof(S, f), (int64_t)sizeof(((S *)0)->f), FIELD_KIND(S, f)},
typedef char params_fields_cover_params[(0 PARAMS_FIELDS(FIELD_SIZE)) == sizeof(Params) ? 1 : -1];
typedef char common_fields_cover_common[(0 COMMON_FIELDS(FIELD_SIZE)) == sizeof(Common) ? 1 : -1];
static const FieldLayout params_layout[] = {PARAMS_FIELDS(FIELD_LAYOUT)};
static const FieldLayout common_layout[] = {COMMON_FIELDS(FIELD_LAYOUT)};

/* struct_name "Params" or "Common": writes its sizeof to *size and the first cap fields' names,
 * offsets, sizes and kinds; returns the number of fields (-1 for another name). */
int64_t FN(torchsga_struct_layout)(const char *struct_name, int64_t *size, const char **names, int64_t *offsets,
                                   int64_t *sizes, int64_t *kinds, int64_t cap) {
    const FieldLayout *fields;
    int64_t n;
    if (strcmp(struct_name, "Params") == 0) {
        fields = params_layout; n = (int64_t)(sizeof params_layout / sizeof *params_layout); *size = sizeof(Params);
    } else if (strcmp(struct_name, "Common") == 0) {
        fields = common_layout; n = (int64_t)(sizeof common_layout / sizeof *common_layout); *size = sizeof(Common);
    } else {
        return -1;
    }
    for (int64_t j = 0; j < n && j < cap; ++j) {
        names[j] = fields[j].name; offsets[j] = fields[j].offset; sizes[j] = fields[j].size; kinds[j] = fields[j].kind;
    }
    return n;
}

#if REAL_BITS == 64 /* once per library: what it was built from and with */
#ifndef TORCHSGA_BUILD_KEY
#define TORCHSGA_BUILD_KEY "unkeyed"
#endif
/* the key of the source and flags the library was built from (torchsga/fast/_build.py's build_key) */
const char *torchsga_build_key(void) { return TORCHSGA_BUILD_KEY; }
#endif

#endif /* SIMD_ONLY */
