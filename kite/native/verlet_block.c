/* The fast tier's block step with explicit vectors, for float and double: compiled on first
 * use by kite/native/__init__.py for this machine (-march=native) and called from
 * kernels.advance_blocks. Needs AVX-512, or AVX2 with FMA. */
#include <immintrin.h>
#include <stddef.h>
#include <stdint.h>

#if !defined(__AVX512F__) && !(defined(__AVX2__) && defined(__FMA__))
#error "kites: the native block kernel needs AVX-512, or AVX2 with FMA"
#endif

/* model.h is written by kite/model.py from its tables (c_header) into the build directory:
 * the params and geometry fields that struct params and struct geometry hold. */
#include "model.h"
#define LANES KITES_LANES

/* Lanes a vector holds in float32, which kites_vector_lanes() reports. */
#ifdef __AVX512F__
int64_t kites_vector_lanes(void) { return 16; }
#else
int64_t kites_vector_lanes(void) { return 8; }
#endif

/* -- float ---------------------------------------------------------------------------- */
typedef float real;
#define SFX(name) name##_f32
#ifdef __AVX512F__
typedef __m512 V;
#define W 16
#define VL _mm512_load_ps
#define VS _mm512_store_ps
#define VB _mm512_set1_ps
#define VADD _mm512_add_ps
#define VSUB _mm512_sub_ps
#define VMUL _mm512_mul_ps
#define VDIV _mm512_div_ps
#define VSQRT _mm512_sqrt_ps
#define VMAX _mm512_max_ps
#define VMIN _mm512_min_ps
#define VFMA _mm512_fmadd_ps   /* a b + c */
#define VFNMA _mm512_fnmadd_ps /* c - a b */
#define VKEEP_POSITIVE(m, v) _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(m, _mm512_setzero_ps(), _CMP_GT_OQ), v)
#define VANY_POSITIVE(m) (_mm512_cmp_ps_mask(m, _mm512_setzero_ps(), _CMP_GT_OQ) != 0)
#define VRSQRT _mm512_rsqrt14_ps
#define VROUND(v) _mm512_roundscale_ps(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)
#define FAST_RSQRT 1
#else
typedef __m256 V;
#define W 8
#define VL _mm256_load_ps
#define VS _mm256_store_ps
#define VB _mm256_set1_ps
#define VADD _mm256_add_ps
#define VSUB _mm256_sub_ps
#define VMUL _mm256_mul_ps
#define VDIV _mm256_div_ps
#define VSQRT _mm256_sqrt_ps
#define VMAX _mm256_max_ps
#define VMIN _mm256_min_ps
#define VFMA _mm256_fmadd_ps
#define VFNMA _mm256_fnmadd_ps
#define VKEEP_POSITIVE(m, v) _mm256_and_ps(v, _mm256_cmp_ps(m, _mm256_setzero_ps(), _CMP_GT_OQ))
#define VANY_POSITIVE(m) (_mm256_movemask_ps(_mm256_cmp_ps(m, _mm256_setzero_ps(), _CMP_GT_OQ)) != 0)
#define VRSQRT _mm256_rsqrt_ps
#define VROUND(v) _mm256_round_ps(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)
#define FAST_RSQRT 1
#endif
#include "verlet_block.h"
#undef SFX
#undef W
#undef VL
#undef VS
#undef VB
#undef VADD
#undef VSUB
#undef VMUL
#undef VDIV
#undef VSQRT
#undef VMAX
#undef VMIN
#undef VFMA
#undef VFNMA
#undef VKEEP_POSITIVE
#undef VANY_POSITIVE
#undef VRSQRT
#undef VROUND
#undef FAST_RSQRT
#define real real_f64

/* -- double: exact square roots and divisions, as the reference tier ------------------------ */
typedef double real_f64;
#define SFX(name) name##_f64
#define FAST_RSQRT 0
#ifdef __AVX512F__
#define V V_f64
typedef __m512d V_f64;
#define W 8
#define VL _mm512_load_pd
#define VS _mm512_store_pd
#define VB _mm512_set1_pd
#define VADD _mm512_add_pd
#define VSUB _mm512_sub_pd
#define VMUL _mm512_mul_pd
#define VDIV _mm512_div_pd
#define VSQRT _mm512_sqrt_pd
#define VMAX _mm512_max_pd
#define VMIN _mm512_min_pd
#define VFMA _mm512_fmadd_pd
#define VFNMA _mm512_fnmadd_pd
#define VKEEP_POSITIVE(m, v) _mm512_maskz_mov_pd(_mm512_cmp_pd_mask(m, _mm512_setzero_pd(), _CMP_GT_OQ), v)
#define VANY_POSITIVE(m) (_mm512_cmp_pd_mask(m, _mm512_setzero_pd(), _CMP_GT_OQ) != 0)
#define VROUND(v) _mm512_roundscale_pd(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)
#else
#define V V_f64
typedef __m256d V_f64;
#define W 4
#define VL _mm256_load_pd
#define VS _mm256_store_pd
#define VB _mm256_set1_pd
#define VADD _mm256_add_pd
#define VSUB _mm256_sub_pd
#define VMUL _mm256_mul_pd
#define VDIV _mm256_div_pd
#define VSQRT _mm256_sqrt_pd
#define VMAX _mm256_max_pd
#define VMIN _mm256_min_pd
#define VFMA _mm256_fmadd_pd
#define VFNMA _mm256_fnmadd_pd
#define VKEEP_POSITIVE(m, v) _mm256_and_pd(v, _mm256_cmp_pd(m, _mm256_setzero_pd(), _CMP_GT_OQ))
#define VANY_POSITIVE(m) (_mm256_movemask_pd(_mm256_cmp_pd(m, _mm256_setzero_pd(), _CMP_GT_OQ)) != 0)
#define VROUND(v) _mm256_round_pd(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)
#endif
#include "verlet_block.h"
