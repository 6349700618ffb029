//! Vectorised element-wise kernels (exp, softmax pieces, dot/axpy) with run-time CPU-feature
//! dispatch: AVX-512F, then AVX2+FMA, then portable scalar code. The binary is never built with
//! `target-cpu=native`; the wide paths are chosen once per process from `cpuid`.
//!
//! All paths evaluate the same polynomial, so results differ across paths only by FMA rounding.

use std::sync::OnceLock;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
    Scalar,
}

/// The instruction set the kernels use on this machine (detected once).
pub fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            if std::env::var_os("MAKEGNN_FORCE_SCALAR").is_some() {
                return Isa::Scalar;
            }
            if is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                return Isa::Avx2;
            }
        }
        Isa::Scalar
    })
}

// Cephes-style expf: x = n ln2 + r, |r| <= ln2/2, degree-5 minimax polynomial for e^r.
const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
const EXP_HI: f32 = 88.376_26;
const EXP_LO: f32 = -87.336_55;
const P0: f32 = 1.987_569_1e-4;
const P1: f32 = 1.398_199_9e-3;
const P2: f32 = 8.333_452e-3;
const P3: f32 = 4.166_579_6e-2;
const P4: f32 = 1.666_666_5e-1;
const P5: f32 = 0.5;

/// Scalar version of the vector exp (same polynomial). Returns 0 below the f32 normal range.
#[inline]
pub fn exp_scalar(x: f32) -> f32 {
    if x < EXP_LO {
        return 0.0;
    }
    let x = x.min(EXP_HI);
    let n = (x * LOG2E).round();
    let r = x - n * LN2_HI - n * LN2_LO;
    let r2 = r * r;
    let p = ((((P0 * r + P1) * r + P2) * r + P3) * r + P4) * r + P5;
    let y = p * r2 + r + 1.0;
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// `x[i] = exp(x[i] - shift)`, returns the sum of the results (in f32, fixed lane order).
pub fn exp_shift_sum(x: &mut [f32], shift: f32) -> f32 {
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::exp_shift_sum_avx512(x, shift) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::exp_shift_sum_avx2(x, shift) },
        _ => {
            let mut s = 0.0;
            for v in x.iter_mut() {
                *v = exp_scalar(*v - shift);
                s += *v;
            }
            s
        }
    }
}

// 2^r on [-1/2, 1/2]: Taylor coefficients of e^(r ln 2), relative error below 2e-7.
const E2: [f32; 7] = [
    1.0,
    std::f32::consts::LN_2,
    0.240_226_5,
    0.055_504_11,
    0.009_618_129,
    0.001_333_356,
    0.000_154_035_3,
];
const EXP2_LO: f32 = -126.0;

/// Scalar base-2 exponential (same polynomial as the vector path).
#[inline]
pub fn exp2_scalar(x: f32) -> f32 {
    if x < EXP2_LO {
        return 0.0;
    }
    let x = x.min(127.0);
    let n = x.round();
    let r = x - n;
    let p = E2[0] + r * (E2[1] + r * (E2[2] + r * (E2[3] + r * (E2[4] + r * (E2[5] + r * E2[6])))));
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// `x[i] = 2^(x[i] - shift)`, returns the sum of the results. Attention logits are kept in
/// base 2 (log2(e) folded into the query projection), which saves the range-reduction multiply;
/// on AVX-512 the scaling by 2^n is one `vscalefps`.
pub fn exp2_shift_sum(x: &mut [f32], shift: f32) -> f32 {
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::exp2_shift_sum_avx512(x, shift) },
        _ => {
            let mut s = 0.0;
            for v in x.iter_mut() {
                *v = exp2_scalar(*v - shift);
                s += *v;
            }
            s
        }
    }
}

/// Maximum of a slice (-inf for an empty one). NaN-free input is assumed (validated upstream).
pub fn max(x: &[f32]) -> f32 {
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::max_avx512(x) },
        _ => x.iter().copied().fold(f32::NEG_INFINITY, f32::max),
    }
}

/// Dot product with a fixed accumulation order for a given length.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::dot_avx512(a, b) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::dot_avx2(a, b) },
        _ => {
            let mut acc = [0.0f32; 8];
            let chunks = a.len() / 8;
            for c in 0..chunks {
                for l in 0..8 {
                    acc[l] += a[c * 8 + l] * b[c * 8 + l];
                }
            }
            let mut s: f32 = acc.iter().sum();
            for i in chunks * 8..a.len() {
                s += a[i] * b[i];
            }
            s
        }
    }
}

/// `y += alpha * x`.
pub fn axpy(y: &mut [f32], alpha: f32, x: &[f32]) {
    debug_assert_eq!(x.len(), y.len());
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::axpy_avx512(y, alpha, x) },
        _ => {
            for (yv, xv) in y.iter_mut().zip(x) {
                *yv += alpha * *xv;
            }
        }
    }
}

/// `max_j (a[j] + b[j])` (-inf for empty slices).
pub fn max_of_sum(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::max_of_sum_avx512(a, b) },
        _ => a
            .iter()
            .zip(b)
            .map(|(x, y)| x + y)
            .fold(f32::NEG_INFINITY, f32::max),
    }
}

/// `sum_j exp(a[j] + b[j] - shift)`, reading only (a log-sum-exp's sum, fixed lane order).
pub fn exp_sum_of_sum(a: &[f32], b: &[f32], shift: f32) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::exp_sum_of_sum_avx512(a, b, shift) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::exp_sum_of_sum_avx2(a, b, shift) },
        _ => {
            let mut s = 0.0;
            for (x, y) in a.iter().zip(b) {
                s += exp_scalar(x + y - shift);
            }
            s
        }
    }
}

/// `acc[j] = max(acc[j], x[j] + c)`.
pub fn max_acc(acc: &mut [f32], x: &[f32], c: f32) {
    debug_assert_eq!(acc.len(), x.len());
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::max_acc_avx512(acc, x, c) },
        _ => {
            for (a, v) in acc.iter_mut().zip(x) {
                *a = a.max(v + c);
            }
        }
    }
}

/// `acc[j] += exp(x[j] + c - shift[j])`: a column log-sum-exp's sum, one row at a time.
pub fn exp_acc(acc: &mut [f32], x: &[f32], c: f32, shift: &[f32]) {
    debug_assert!(acc.len() == x.len() && x.len() == shift.len());
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::exp_acc_avx512(acc, x, c, shift) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::exp_acc_avx2(acc, x, c, shift) },
        _ => {
            for ((a, v), s) in acc.iter_mut().zip(x).zip(shift) {
                *a += exp_scalar(v + c - s);
            }
        }
    }
}

/// `acc[j] += w[j] * exp(x[j] - shift[j])`: combines partial log-sum-exps (sums `w` at maxima
/// `x`) at a common maximum `shift`.
pub fn scaled_exp_acc(acc: &mut [f32], w: &[f32], x: &[f32], shift: &[f32]) {
    debug_assert!(acc.len() == w.len() && w.len() == x.len() && x.len() == shift.len());
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::scaled_exp_acc_avx512(acc, w, x, shift) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::scaled_exp_acc_avx2(acc, w, x, shift) },
        _ => {
            for (((a, wv), v), s) in acc.iter_mut().zip(w).zip(x).zip(shift) {
                *a += wv * exp_scalar(v - s);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f")]
    unsafe fn exp512(x: __m512) -> __m512 {
        let lo_mask = _mm512_cmp_ps_mask(x, _mm512_set1_ps(EXP_LO), _CMP_LT_OQ);
        let x = _mm512_min_ps(
            _mm512_max_ps(x, _mm512_set1_ps(EXP_LO)),
            _mm512_set1_ps(EXP_HI),
        );
        let n = _mm512_roundscale_ps(
            _mm512_mul_ps(x, _mm512_set1_ps(LOG2E)),
            _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC,
        );
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
        let r2 = _mm512_mul_ps(r, r);
        let mut p = _mm512_fmadd_ps(_mm512_set1_ps(P0), r, _mm512_set1_ps(P1));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(P2));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(P3));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(P4));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(P5));
        let y = _mm512_add_ps(_mm512_fmadd_ps(p, r2, r), _mm512_set1_ps(1.0));
        let ni = _mm512_cvtps_epi32(n);
        let pow = _mm512_slli_epi32::<23>(_mm512_add_epi32(ni, _mm512_set1_epi32(127)));
        let y = _mm512_mul_ps(y, _mm512_castsi512_ps(pow));
        _mm512_mask_mov_ps(y, lo_mask, _mm512_setzero_ps())
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn exp2_512(x: __m512) -> __m512 {
        // Below 2^-126 the result is 0, as in `exp2_scalar`: a denormal here would slow every
        // later multiply that reads it (sharp attention produces many such weights).
        let lo_mask = _mm512_cmp_ps_mask(x, _mm512_set1_ps(EXP2_LO), _CMP_LT_OQ);
        let x = _mm512_max_ps(x, _mm512_set1_ps(EXP2_LO - 1.0));
        let n = _mm512_roundscale_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
        let r = _mm512_sub_ps(x, n);
        let mut p = _mm512_fmadd_ps(_mm512_set1_ps(E2[6]), r, _mm512_set1_ps(E2[5]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(E2[4]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(E2[3]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(E2[2]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(E2[1]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(E2[0]));
        _mm512_mask_mov_ps(_mm512_scalef_ps(p, n), lo_mask, _mm512_setzero_ps())
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn exp2_shift_sum_avx512(x: &mut [f32], shift: f32) -> f32 {
        let n = x.len();
        let sh = _mm512_set1_ps(shift);
        let mut acc0 = _mm512_setzero_ps();
        let mut acc1 = _mm512_setzero_ps();
        let p = x.as_mut_ptr();
        let mut i = 0;
        while i + 32 <= n {
            let v0 = exp2_512(_mm512_sub_ps(_mm512_loadu_ps(p.add(i)), sh));
            let v1 = exp2_512(_mm512_sub_ps(_mm512_loadu_ps(p.add(i + 16)), sh));
            _mm512_storeu_ps(p.add(i), v0);
            _mm512_storeu_ps(p.add(i + 16), v1);
            acc0 = _mm512_add_ps(acc0, v0);
            acc1 = _mm512_add_ps(acc1, v1);
            i += 32;
        }
        while i + 16 <= n {
            let v = exp2_512(_mm512_sub_ps(_mm512_loadu_ps(p.add(i)), sh));
            _mm512_storeu_ps(p.add(i), v);
            acc0 = _mm512_add_ps(acc0, v);
            i += 16;
        }
        if i < n {
            let m: __mmask16 = ((1u32 << (n - i)) - 1) as __mmask16;
            let v = exp2_512(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, p.add(i)), sh));
            let v = _mm512_maskz_mov_ps(m, v);
            _mm512_mask_storeu_ps(p.add(i), m, v);
            acc1 = _mm512_add_ps(acc1, v);
        }
        _mm512_reduce_add_ps(_mm512_add_ps(acc0, acc1))
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn exp_shift_sum_avx512(x: &mut [f32], shift: f32) -> f32 {
        let n = x.len();
        let sh = _mm512_set1_ps(shift);
        let mut acc = _mm512_setzero_ps();
        let mut i = 0;
        let p = x.as_mut_ptr();
        while i + 16 <= n {
            let v = exp512(_mm512_sub_ps(_mm512_loadu_ps(p.add(i)), sh));
            _mm512_storeu_ps(p.add(i), v);
            acc = _mm512_add_ps(acc, v);
            i += 16;
        }
        if i < n {
            let m: __mmask16 = ((1u32 << (n - i)) - 1) as __mmask16;
            let v = _mm512_maskz_loadu_ps(m, p.add(i));
            let v = exp512(_mm512_sub_ps(v, sh));
            let v = _mm512_maskz_mov_ps(m, v);
            _mm512_mask_storeu_ps(p.add(i), m, v);
            acc = _mm512_add_ps(acc, v);
        }
        _mm512_reduce_add_ps(acc)
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn max_avx512(x: &[f32]) -> f32 {
        let n = x.len();
        let p = x.as_ptr();
        let mut acc = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut i = 0;
        while i + 16 <= n {
            acc = _mm512_max_ps(acc, _mm512_loadu_ps(p.add(i)));
            i += 16;
        }
        let mut m = _mm512_reduce_max_ps(acc);
        while i < n {
            m = m.max(*p.add(i));
            i += 1;
        }
        m
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn dot_avx512(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len();
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut a0 = _mm512_setzero_ps();
        let mut a1 = _mm512_setzero_ps();
        let mut i = 0;
        while i + 32 <= n {
            a0 = _mm512_fmadd_ps(_mm512_loadu_ps(pa.add(i)), _mm512_loadu_ps(pb.add(i)), a0);
            a1 = _mm512_fmadd_ps(
                _mm512_loadu_ps(pa.add(i + 16)),
                _mm512_loadu_ps(pb.add(i + 16)),
                a1,
            );
            i += 32;
        }
        while i + 16 <= n {
            a0 = _mm512_fmadd_ps(_mm512_loadu_ps(pa.add(i)), _mm512_loadu_ps(pb.add(i)), a0);
            i += 16;
        }
        if i < n {
            let m: __mmask16 = ((1u32 << (n - i)) - 1) as __mmask16;
            a1 = _mm512_fmadd_ps(
                _mm512_maskz_loadu_ps(m, pa.add(i)),
                _mm512_maskz_loadu_ps(m, pb.add(i)),
                a1,
            );
        }
        _mm512_reduce_add_ps(_mm512_add_ps(a0, a1))
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn axpy_avx512(y: &mut [f32], alpha: f32, x: &[f32]) {
        let n = y.len();
        let (py, px) = (y.as_mut_ptr(), x.as_ptr());
        let al = _mm512_set1_ps(alpha);
        let mut i = 0;
        while i + 16 <= n {
            let v = _mm512_fmadd_ps(al, _mm512_loadu_ps(px.add(i)), _mm512_loadu_ps(py.add(i)));
            _mm512_storeu_ps(py.add(i), v);
            i += 16;
        }
        if i < n {
            let m: __mmask16 = ((1u32 << (n - i)) - 1) as __mmask16;
            let v = _mm512_fmadd_ps(
                al,
                _mm512_maskz_loadu_ps(m, px.add(i)),
                _mm512_maskz_loadu_ps(m, py.add(i)),
            );
            _mm512_mask_storeu_ps(py.add(i), m, v);
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn exp256(x: __m256) -> __m256 {
        let lo = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(EXP_LO));
        let x = _mm256_min_ps(
            _mm256_max_ps(x, _mm256_set1_ps(EXP_LO)),
            _mm256_set1_ps(EXP_HI),
        );
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm256_mul_ps(x, _mm256_set1_ps(LOG2E)),
        );
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
        let r2 = _mm256_mul_ps(r, r);
        let mut p = _mm256_fmadd_ps(_mm256_set1_ps(P0), r, _mm256_set1_ps(P1));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(P2));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(P3));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(P4));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(P5));
        let y = _mm256_add_ps(_mm256_fmadd_ps(p, r2, r), _mm256_set1_ps(1.0));
        let ni = _mm256_cvtps_epi32(n);
        let pow = _mm256_slli_epi32::<23>(_mm256_add_epi32(ni, _mm256_set1_epi32(127)));
        let y = _mm256_mul_ps(y, _mm256_castsi256_ps(pow));
        _mm256_andnot_ps(lo, y)
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn exp_shift_sum_avx2(x: &mut [f32], shift: f32) -> f32 {
        let n = x.len();
        let sh = _mm256_set1_ps(shift);
        let mut acc = _mm256_setzero_ps();
        let p = x.as_mut_ptr();
        let mut i = 0;
        while i + 8 <= n {
            let v = exp256(_mm256_sub_ps(_mm256_loadu_ps(p.add(i)), sh));
            _mm256_storeu_ps(p.add(i), v);
            acc = _mm256_add_ps(acc, v);
            i += 8;
        }
        let mut lanes = [0.0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), acc);
        let mut s: f32 = lanes.iter().sum();
        while i < n {
            let v = exp_scalar(*p.add(i) - shift);
            *p.add(i) = v;
            s += v;
            i += 1;
        }
        s
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len();
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut acc = _mm256_setzero_ps();
        let mut i = 0;
        while i + 8 <= n {
            acc = _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)), acc);
            i += 8;
        }
        let mut lanes = [0.0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), acc);
        let mut s: f32 = lanes.iter().sum();
        while i < n {
            s += *pa.add(i) * *pb.add(i);
            i += 1;
        }
        s
    }
    #[inline(always)]
    fn tail_mask(left: usize) -> __mmask16 {
        ((1u32 << left) - 1) as __mmask16
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn max_of_sum_avx512(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len();
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut acc = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut i = 0;
        while i + 16 <= n {
            let v = _mm512_add_ps(_mm512_loadu_ps(pa.add(i)), _mm512_loadu_ps(pb.add(i)));
            acc = _mm512_max_ps(acc, v);
            i += 16;
        }
        if i < n {
            let m = tail_mask(n - i);
            let v = _mm512_add_ps(
                _mm512_maskz_loadu_ps(m, pa.add(i)),
                _mm512_maskz_loadu_ps(m, pb.add(i)),
            );
            acc = _mm512_mask_max_ps(acc, m, acc, v);
        }
        _mm512_reduce_max_ps(acc)
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn exp_sum_of_sum_avx512(a: &[f32], b: &[f32], shift: f32) -> f32 {
        let n = a.len();
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let sh = _mm512_set1_ps(shift);
        let mut acc0 = _mm512_setzero_ps();
        let mut acc1 = _mm512_setzero_ps();
        let mut i = 0;
        while i + 32 <= n {
            let x0 = _mm512_add_ps(_mm512_loadu_ps(pa.add(i)), _mm512_loadu_ps(pb.add(i)));
            let x1 = _mm512_add_ps(
                _mm512_loadu_ps(pa.add(i + 16)),
                _mm512_loadu_ps(pb.add(i + 16)),
            );
            acc0 = _mm512_add_ps(acc0, exp512(_mm512_sub_ps(x0, sh)));
            acc1 = _mm512_add_ps(acc1, exp512(_mm512_sub_ps(x1, sh)));
            i += 32;
        }
        while i + 16 <= n {
            let x = _mm512_add_ps(_mm512_loadu_ps(pa.add(i)), _mm512_loadu_ps(pb.add(i)));
            acc0 = _mm512_add_ps(acc0, exp512(_mm512_sub_ps(x, sh)));
            i += 16;
        }
        if i < n {
            let m = tail_mask(n - i);
            let x = _mm512_add_ps(
                _mm512_maskz_loadu_ps(m, pa.add(i)),
                _mm512_maskz_loadu_ps(m, pb.add(i)),
            );
            acc1 = _mm512_add_ps(acc1, _mm512_maskz_mov_ps(m, exp512(_mm512_sub_ps(x, sh))));
        }
        _mm512_reduce_add_ps(_mm512_add_ps(acc0, acc1))
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn max_acc_avx512(acc: &mut [f32], x: &[f32], c: f32) {
        let n = acc.len();
        let (pa, px) = (acc.as_mut_ptr(), x.as_ptr());
        let cv = _mm512_set1_ps(c);
        let mut i = 0;
        while i + 16 <= n {
            let v = _mm512_add_ps(_mm512_loadu_ps(px.add(i)), cv);
            _mm512_storeu_ps(pa.add(i), _mm512_max_ps(_mm512_loadu_ps(pa.add(i)), v));
            i += 16;
        }
        if i < n {
            let m = tail_mask(n - i);
            let v = _mm512_add_ps(_mm512_maskz_loadu_ps(m, px.add(i)), cv);
            let a = _mm512_maskz_loadu_ps(m, pa.add(i));
            _mm512_mask_storeu_ps(pa.add(i), m, _mm512_max_ps(a, v));
        }
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn exp_acc_avx512(acc: &mut [f32], x: &[f32], c: f32, shift: &[f32]) {
        let n = acc.len();
        let (pa, px, ps) = (acc.as_mut_ptr(), x.as_ptr(), shift.as_ptr());
        let cv = _mm512_set1_ps(c);
        let mut i = 0;
        while i + 16 <= n {
            let e = _mm512_sub_ps(
                _mm512_add_ps(_mm512_loadu_ps(px.add(i)), cv),
                _mm512_loadu_ps(ps.add(i)),
            );
            _mm512_storeu_ps(
                pa.add(i),
                _mm512_add_ps(_mm512_loadu_ps(pa.add(i)), exp512(e)),
            );
            i += 16;
        }
        if i < n {
            let m = tail_mask(n - i);
            let e = _mm512_sub_ps(
                _mm512_add_ps(_mm512_maskz_loadu_ps(m, px.add(i)), cv),
                _mm512_maskz_loadu_ps(m, ps.add(i)),
            );
            let a = _mm512_maskz_loadu_ps(m, pa.add(i));
            _mm512_mask_storeu_ps(pa.add(i), m, _mm512_add_ps(a, exp512(e)));
        }
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn scaled_exp_acc_avx512(acc: &mut [f32], w: &[f32], x: &[f32], shift: &[f32]) {
        let n = acc.len();
        let (pa, pw, px, ps) = (acc.as_mut_ptr(), w.as_ptr(), x.as_ptr(), shift.as_ptr());
        let mut i = 0;
        while i + 16 <= n {
            let e = exp512(_mm512_sub_ps(
                _mm512_loadu_ps(px.add(i)),
                _mm512_loadu_ps(ps.add(i)),
            ));
            let v = _mm512_fmadd_ps(_mm512_loadu_ps(pw.add(i)), e, _mm512_loadu_ps(pa.add(i)));
            _mm512_storeu_ps(pa.add(i), v);
            i += 16;
        }
        if i < n {
            let m = tail_mask(n - i);
            let e = exp512(_mm512_sub_ps(
                _mm512_maskz_loadu_ps(m, px.add(i)),
                _mm512_maskz_loadu_ps(m, ps.add(i)),
            ));
            let v = _mm512_fmadd_ps(
                _mm512_maskz_loadu_ps(m, pw.add(i)),
                e,
                _mm512_maskz_loadu_ps(m, pa.add(i)),
            );
            _mm512_mask_storeu_ps(pa.add(i), m, v);
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn exp_sum_of_sum_avx2(a: &[f32], b: &[f32], shift: f32) -> f32 {
        let n = a.len();
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let sh = _mm256_set1_ps(shift);
        let mut acc = _mm256_setzero_ps();
        let mut i = 0;
        while i + 8 <= n {
            let x = _mm256_add_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)));
            acc = _mm256_add_ps(acc, exp256(_mm256_sub_ps(x, sh)));
            i += 8;
        }
        let mut lanes = [0.0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), acc);
        let mut s: f32 = lanes.iter().sum();
        while i < n {
            s += exp_scalar(*pa.add(i) + *pb.add(i) - shift);
            i += 1;
        }
        s
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn exp_acc_avx2(acc: &mut [f32], x: &[f32], c: f32, shift: &[f32]) {
        let n = acc.len();
        let (pa, px, ps) = (acc.as_mut_ptr(), x.as_ptr(), shift.as_ptr());
        let cv = _mm256_set1_ps(c);
        let mut i = 0;
        while i + 8 <= n {
            let e = _mm256_sub_ps(
                _mm256_add_ps(_mm256_loadu_ps(px.add(i)), cv),
                _mm256_loadu_ps(ps.add(i)),
            );
            _mm256_storeu_ps(
                pa.add(i),
                _mm256_add_ps(_mm256_loadu_ps(pa.add(i)), exp256(e)),
            );
            i += 8;
        }
        while i < n {
            *pa.add(i) += exp_scalar(*px.add(i) + c - *ps.add(i));
            i += 1;
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn scaled_exp_acc_avx2(acc: &mut [f32], w: &[f32], x: &[f32], shift: &[f32]) {
        let n = acc.len();
        let (pa, pw, px, ps) = (acc.as_mut_ptr(), w.as_ptr(), x.as_ptr(), shift.as_ptr());
        let mut i = 0;
        while i + 8 <= n {
            let e = exp256(_mm256_sub_ps(
                _mm256_loadu_ps(px.add(i)),
                _mm256_loadu_ps(ps.add(i)),
            ));
            let v = _mm256_fmadd_ps(_mm256_loadu_ps(pw.add(i)), e, _mm256_loadu_ps(pa.add(i)));
            _mm256_storeu_ps(pa.add(i), v);
            i += 8;
        }
        while i < n {
            *pa.add(i) += *pw.add(i) * exp_scalar(*px.add(i) - *ps.add(i));
            i += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_libm() {
        let mut xs: Vec<f32> = (0..2000).map(|i| -90.0 + i as f32 * 0.089).collect();
        let want: Vec<f32> = xs.iter().map(|x| x.exp()).collect();
        let s = exp_shift_sum(&mut xs, 0.0);
        let mut total = 0.0f64;
        for (got, w) in xs.iter().zip(&want) {
            total += *got as f64;
            if *w > 1e-37 {
                assert!(((got - w) / w).abs() < 3e-7, "{got} vs {w}");
            } else {
                assert!(got.abs() < 1e-36);
            }
        }
        assert!(s.is_infinite() || ((s as f64 - total) / total).abs() < 1e-5);
        let mut small: Vec<f32> = (0..100).map(|i| i as f32 * 0.05 - 2.0).collect();
        let want_sum: f64 = small.iter().map(|x| (*x as f64).exp()).sum();
        let got_sum = exp_shift_sum(&mut small, 0.0) as f64;
        assert!(((got_sum - want_sum) / want_sum).abs() < 1e-5);
        for x in [-10.0f32, -1.0, 0.0, 0.5, 3.0] {
            assert!(((exp_scalar(x) - x.exp()) / x.exp()).abs() < 3e-7);
        }
    }

    #[test]
    fn exp2_matches_libm() {
        for n in [0usize, 1, 15, 16, 17, 31, 32, 33, 1000] {
            let mut xs: Vec<f32> = (0..n).map(|i| -130.0 + i as f32 * 0.137).collect();
            let want: Vec<f64> = xs.iter().map(|x| (*x as f64).exp2()).collect();
            let s = exp2_shift_sum(&mut xs, 0.0) as f64;
            for (got, w) in xs.iter().zip(&want) {
                if *w > 1e-37 {
                    assert!(((*got as f64 - w) / w).abs() < 4e-7, "{got} vs {w}");
                } else {
                    assert!((*got as f64) < 1e-36);
                }
            }
            let total: f64 = want.iter().sum();
            if n > 0 {
                assert!(((s - total) / total.max(1e-30)).abs() < 1e-5);
            }
        }
        for x in [-10.5f32, -1.0, 0.0, 0.25, 3.0] {
            assert!(((exp2_scalar(x) as f64 - (x as f64).exp2()) / (x as f64).exp2()).abs() < 4e-7);
        }
    }

    #[test]
    fn dot_axpy_max_tails() {
        for n in [0usize, 1, 7, 16, 17, 33, 100] {
            let a: Vec<f32> = (0..n).map(|i| i as f32 * 0.5 - 3.0).collect();
            let b: Vec<f32> = (0..n).map(|i| 1.0 - i as f32 * 0.25).collect();
            let want: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!((dot(&a, &b) - want).abs() <= 1e-3 * (1.0 + want.abs()));
            let mut y = b.clone();
            axpy(&mut y, 2.0, &a);
            for i in 0..n {
                assert_eq!(y[i], b[i] + 2.0 * a[i]);
            }
            let m = a.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(max(&a), m);
        }
    }
    #[test]
    fn log_sum_exp_kernels_match_scalar() {
        for n in [0usize, 1, 7, 8, 15, 16, 17, 31, 32, 33, 100, 1025] {
            let a: Vec<f32> = (0..n)
                .map(|i| ((i * 37) % 101) as f32 * 0.7 - 40.0)
                .collect();
            let b: Vec<f32> = (0..n)
                .map(|i| ((i * 13) % 29) as f32 * -1.3 + 5.0)
                .collect();
            let sh: Vec<f32> = (0..n).map(|i| (i % 5) as f32 * 2.0).collect();
            let want_max = a
                .iter()
                .zip(&b)
                .map(|(x, y)| x + y)
                .fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(max_of_sum(&a, &b), want_max);
            let shift = if n > 0 { want_max } else { 0.0 };
            let want: f64 = a
                .iter()
                .zip(&b)
                .map(|(x, y)| ((x + y - shift) as f64).exp())
                .sum();
            let got = exp_sum_of_sum(&a, &b, shift) as f64;
            assert!(
                (got - want).abs() <= 1e-5 * want.max(1e-30),
                "{n}: {got} vs {want}"
            );
            let mut acc: Vec<f32> = (0..n).map(|i| i as f32 - 50.0).collect();
            let mut want_acc = acc.clone();
            max_acc(&mut acc, &a, 1.5);
            for j in 0..n {
                want_acc[j] = want_acc[j].max(a[j] + 1.5);
            }
            assert_eq!(acc, want_acc);
            let mut e = vec![0.25f32; n];
            exp_acc(&mut e, &a, 30.0, &sh);
            for j in 0..n {
                let w = 0.25 + ((a[j] + 30.0 - sh[j]) as f64).exp();
                assert!(((e[j] as f64 - w) / w).abs() < 1e-6, "{n} {j}");
            }
            let mut s = vec![1.0f32; n];
            scaled_exp_acc(&mut s, &b, &a, &sh);
            for j in 0..n {
                let w = 1.0 + b[j] as f64 * ((a[j] - sh[j]) as f64).exp();
                assert!((s[j] as f64 - w).abs() < 1e-6 * (1.0 + w.abs()), "{n} {j}");
            }
        }
    }
}
