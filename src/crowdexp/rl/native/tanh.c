/* tanh over a float32 array: the activation of the PPO networks on the CPU.
 *
 * torch's CPU tanh runs at ~3.5 ns per element on an AVX2 machine, which made it a third of a
 * PPO minibatch. This is the rational approximation that Eigen (and through it XLA and
 * TensorFlow) use for float tanh: tanh(x) ~ x P(x^2) / Q(x^2) on x clamped to [-c, c], P of
 * degree 6 and Q of degree 3 in x^2, with x itself returned where |x| < 0.0004. Its error is a
 * few units in the last place (tests/test_native.py compares it with torch.tanh); NaN stays
 * NaN and +-inf give +-1. The AVX2 + FMA loop takes 8 floats at a time; the tail and CPUs
 * without AVX2 use the same operations one float at a time (fmaf), so every element gets the
 * same bits whichever loop computed it.
 *
 * Built on first use by crowdexp/rl/native/__init__.py with the system C compiler.
 */
#include <math.h>
#include <stdint.h>

#define CLAMP 7.99881172180175781f
#define TINY 0.0004f
#define A1 4.89352455891786e-03f
#define A3 6.37261928875436e-04f
#define A5 1.48572235717979e-05f
#define A7 5.12229709037114e-08f
#define A9 -8.60467152213735e-11f
#define A11 2.00018790482477e-13f
#define A13 -2.76076847742355e-16f
#define B0 4.89352518554385e-03f
#define B2 2.26843463243900e-03f
#define B4 1.18534705686654e-04f
#define B6 1.19825839466702e-06f

static inline float tanh_one(float a) {
    /* fminf/fmaxf drop a NaN; keep it explicitly */
    if (a != a) return a;
    float x = fmaxf(fminf(a, CLAMP), -CLAMP);
    if (fabsf(a) < TINY) return a;
    float x2 = x * x;
    float p = fmaf(x2, A13, A11);
    p = fmaf(x2, p, A9);
    p = fmaf(x2, p, A7);
    p = fmaf(x2, p, A5);
    p = fmaf(x2, p, A3);
    p = fmaf(x2, p, A1);
    p = x * p;
    float q = fmaf(x2, B6, B4);
    q = fmaf(x2, q, B2);
    q = fmaf(x2, q, B0);
    return p / q;
}

static void tanh_scalar(const float *x, float *y, int64_t n) {
    for (int64_t i = 0; i < n; ++i) y[i] = tanh_one(x[i]);
}

static void bias_tanh_scalar(float *y, const float *b, int64_t rows, int64_t cols) {
    for (int64_t r = 0; r < rows; ++r, y += cols)
        for (int64_t c = 0; c < cols; ++c) y[c] = tanh_one(y[c] + b[c]);
}

static void tanh_backward_scalar(const float *g, const float *y, float *out, double *grad_b,
                                 int64_t rows, int64_t cols) {
    for (int64_t r = 0; r < rows; ++r, g += cols, y += cols, out += cols)
        for (int64_t c = 0; c < cols; ++c) {
            const float v = g[c] * (1.0f - y[c] * y[c]);
            out[c] = v;
            grad_b[c] += v;
        }
}

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>

__attribute__((target("avx2,fma"))) static inline __m256 tanh8(__m256 a) {
    const __m256 sign = _mm256_set1_ps(-0.0f);
    /* min/max return their second operand when one is NaN: a NaN input stays NaN */
    __m256 x = _mm256_max_ps(_mm256_set1_ps(-CLAMP), _mm256_min_ps(_mm256_set1_ps(CLAMP), a));
    __m256 small = _mm256_cmp_ps(_mm256_andnot_ps(sign, a), _mm256_set1_ps(TINY), _CMP_LT_OQ);
    __m256 x2 = _mm256_mul_ps(x, x);
    __m256 p = _mm256_fmadd_ps(x2, _mm256_set1_ps(A13), _mm256_set1_ps(A11));
    p = _mm256_fmadd_ps(x2, p, _mm256_set1_ps(A9));
    p = _mm256_fmadd_ps(x2, p, _mm256_set1_ps(A7));
    p = _mm256_fmadd_ps(x2, p, _mm256_set1_ps(A5));
    p = _mm256_fmadd_ps(x2, p, _mm256_set1_ps(A3));
    p = _mm256_fmadd_ps(x2, p, _mm256_set1_ps(A1));
    p = _mm256_mul_ps(x, p);
    __m256 q = _mm256_fmadd_ps(x2, _mm256_set1_ps(B6), _mm256_set1_ps(B4));
    q = _mm256_fmadd_ps(x2, q, _mm256_set1_ps(B2));
    q = _mm256_fmadd_ps(x2, q, _mm256_set1_ps(B0));
    return _mm256_blendv_ps(_mm256_div_ps(p, q), a, small);
}

__attribute__((target("avx2,fma"))) static void tanh_avx2(const float *x, float *y, int64_t n) {
    int64_t i = 0;
    for (; i + 8 <= n; i += 8) _mm256_storeu_ps(y + i, tanh8(_mm256_loadu_ps(x + i)));
    tanh_scalar(x + i, y + i, n - i);
}

/* y[r, c] = tanh(y[r, c] + b[c]) for a row-major [rows, cols] block: a Linear layer's bias and
 * activation in one pass over its matmul output */
__attribute__((target("avx2,fma"))) static void bias_tanh_avx2(float *y, const float *b,
                                                               int64_t rows, int64_t cols) {
    for (int64_t r = 0; r < rows; ++r, y += cols) {
        int64_t c = 0;
        for (; c + 8 <= cols; c += 8)
            _mm256_storeu_ps(y + c, tanh8(_mm256_add_ps(_mm256_loadu_ps(y + c),
                                                        _mm256_loadu_ps(b + c))));
        for (; c < cols; ++c) y[c] = tanh_one(y[c] + b[c]);
    }
}

/* the bias gradient's column sums run in float registers over blocks of FLUSH_ROWS rows, each
 * block's sum then added into the float64 total */
#define FLUSH_ROWS 32

__attribute__((target("avx2,fma"))) static inline void flush8(double *dst, __m256 *acc) {
    __m256d lo = _mm256_cvtps_pd(_mm256_castps256_ps128(*acc));
    __m256d hi = _mm256_cvtps_pd(_mm256_extractf128_ps(*acc, 1));
    _mm256_storeu_pd(dst, _mm256_add_pd(_mm256_loadu_pd(dst), lo));
    _mm256_storeu_pd(dst + 4, _mm256_add_pd(_mm256_loadu_pd(dst + 4), hi));
    *acc = _mm256_setzero_ps();
}

__attribute__((target("avx2,fma"))) static void tanh_backward_avx2(
    const float *g, const float *y, float *out, double *grad_b, int64_t rows, int64_t cols) {
    const __m256 one = _mm256_set1_ps(1.0f);
    const int64_t cols8 = cols - cols % 8;
    for (int64_t c0 = 0; c0 < cols8; c0 += 64) { /* blocks of up to 8 vectors of columns */
        const int64_t width = cols8 - c0 < 64 ? (cols8 - c0) / 8 : 8;
        __m256 acc[8];
        for (int j = 0; j < 8; ++j) acc[j] = _mm256_setzero_ps();
        for (int64_t r = 0; r < rows; ++r) {
            const float *gr = g + r * cols + c0, *yr = y + r * cols + c0;
            float *outr = out + r * cols + c0;
            for (int j = 0; j < width; ++j) {
                __m256 yv = _mm256_loadu_ps(yr + 8 * j);
                __m256 v = _mm256_mul_ps(_mm256_loadu_ps(gr + 8 * j),
                                         _mm256_sub_ps(one, _mm256_mul_ps(yv, yv)));
                _mm256_storeu_ps(outr + 8 * j, v);
                acc[j] = _mm256_add_ps(acc[j], v);
            }
            if (r % FLUSH_ROWS == FLUSH_ROWS - 1)
                for (int j = 0; j < width; ++j) flush8(grad_b + c0 + 8 * j, &acc[j]);
        }
        for (int j = 0; j < width; ++j) flush8(grad_b + c0 + 8 * j, &acc[j]);
    }
    if (cols8 < cols) /* the last cols % 8 columns */
        for (int64_t r = 0; r < rows; ++r)
            for (int64_t c = cols8; c < cols; ++c) {
                const float yv = y[r * cols + c];
                const float v = g[r * cols + c] * (1.0f - yv * yv);
                out[r * cols + c] = v;
                grad_b[c] += v;
            }
}

/* 1 where the 8-wide loop runs on this CPU, 0 where only the scalar loop would */
int crowdexp_tanh_vectorized(void) {
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
}

/* y = tanh(x) for n floats; y may be x */
void crowdexp_tanh(const float *x, float *y, int64_t n) {
    if (crowdexp_tanh_vectorized())
        tanh_avx2(x, y, n);
    else
        tanh_scalar(x, y, n);
}

void crowdexp_bias_tanh_(float *y, const float *b, int64_t rows, int64_t cols) {
    if (crowdexp_tanh_vectorized())
        bias_tanh_avx2(y, b, rows, cols);
    else
        bias_tanh_scalar(y, b, rows, cols);
}

/* out = g (1 - y^2) (the gradient through y = tanh(z); out may be g) for row-major [rows, cols]
 * blocks, and grad_b[c] += sum_r out[r, c] (the bias gradient) */
void crowdexp_tanh_backward(const float *g, const float *y, float *out, double *grad_b,
                            int64_t rows, int64_t cols) {
    if (crowdexp_tanh_vectorized())
        tanh_backward_avx2(g, y, out, grad_b, rows, cols);
    else
        tanh_backward_scalar(g, y, out, grad_b, rows, cols);
}
#else
int crowdexp_tanh_vectorized(void) { return 0; }
void crowdexp_tanh_backward(const float *g, const float *y, float *out, double *grad_b,
                            int64_t rows, int64_t cols) {
    tanh_backward_scalar(g, y, out, grad_b, rows, cols);
}
void crowdexp_tanh(const float *x, float *y, int64_t n) { tanh_scalar(x, y, n); }
void crowdexp_bias_tanh_(float *y, const float *b, int64_t rows, int64_t cols) {
    bias_tanh_scalar(y, b, rows, cols);
}
#endif
