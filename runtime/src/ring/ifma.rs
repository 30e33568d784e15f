//! AVX-512 IFMA kernels of the basis conversion (52-bit multiply-add, 8 lanes).
//!
//! Every product y * w mod p (y < 2^52, w < p < 2^51) is a Shoup multiplication with beta = 2^52:
//! with w' = floor(w 2^52 / p), t = floor(y w' / 2^52) (madd52hi), y w - t p lies in [0, 2p) and is read off
//! the low 52 bits of y w and t p (two madd52lo). The k terms of an output are summed without reduction
//! (below 2kp < 2^64) and brought into [0, p) at the end by subtracting p 2^t, t = T..0, wherever that does
//! not wrap (an unsigned min). The scalar path in `basis.rs` computes the same residues; a proptest checks
//! that both agree bit for bit.
//!
//! Unsafe: the intrinsics need the CPU features, which the caller checks at run time (`available`), and
//! the loads and stores are unaligned accesses inside slices whose lengths are asserted before the loop.
#![expect(
    unsafe_code,
    reason = "std::arch AVX-512 IFMA intrinsics behind a run-time feature check"
)]

use std::arch::x86_64::*;

/// Whether this CPU has the features the kernels need (AVX-512 F, DQ and IFMA).
pub fn available() -> bool {
    is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512dq")
        && is_x86_feature_detected!("avx512ifma")
}

/// floor(w 2^52 / m): the 52-bit Shoup companion of w < m.
pub fn shoup52(w: u64, m: u64) -> u64 {
    (((w as u128) << 52) / m as u128) as u64
}

const MASK52: i64 = (1i64 << 52) - 1;

/// y w mod p up to one p, i.e. in [0, 2p): Shoup with beta = 2^52.
#[inline(always)]
unsafe fn mul_shoup52_lazy(y: __m512i, w: __m512i, ws: __m512i, p: __m512i) -> __m512i {
    let zero = _mm512_setzero_si512();
    let t = _mm512_madd52hi_epu64(zero, y, ws);
    let lo = _mm512_madd52lo_epu64(zero, y, w);
    let tp = _mm512_madd52lo_epu64(zero, t, p);
    _mm512_and_si512(_mm512_sub_epi64(lo, tp), _mm512_set1_epi64(MASK52))
}

/// x - m where that does not wrap, else x.
#[inline(always)]
unsafe fn sub_if_ge(x: __m512i, m: __m512i) -> __m512i {
    _mm512_min_epu64(x, _mm512_sub_epi64(x, m))
}

/// y[c] = x[c] * w mod q for a block (x[c] < 2^52, result in [0, q)).
///
/// # Safety
/// The CPU must have the features of `available`; `x` and `y` have the same length, a multiple of 8.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
pub unsafe fn scale_block(x: &[u64], y: &mut [u64], w: u64, ws: u64, q: u64) {
    assert!(x.len() == y.len() && x.len().is_multiple_of(8));
    let (wv, wsv, qv) = (
        _mm512_set1_epi64(w as i64),
        _mm512_set1_epi64(ws as i64),
        _mm512_set1_epi64(q as i64),
    );
    for c in (0..x.len()).step_by(8) {
        let xv = _mm512_loadu_epi64(x.as_ptr().add(c) as *const i64);
        let r = sub_if_ge(mul_shoup52_lazy(xv, wv, wsv, qv), qv);
        _mm512_storeu_epi64(y.as_mut_ptr().add(c) as *mut i64, r);
    }
}

/// u[c] = round(sum_i y_i[c] / q_i) for a block laid out limb-major (`y` holds `inv.len()` rows of
/// `u.len()` words). y_i < 2^52 converts to f64 exactly; the sum's rounding error is far below 1/2 except
/// within ~2^-40 of a half, where the scalar path (the same f64 sum in another order) may round the other
/// way: both are valid centred representatives there, and the property test avoids such inputs.
///
/// # Safety
/// As `scale_block`; `y.len() == inv.len() * u.len()` and `u.len()` is a multiple of 8.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
pub unsafe fn round_quotient_block(y: &[u64], inv: &[f64], u: &mut [u64]) {
    let block = u.len();
    assert!(y.len() == inv.len() * block && block.is_multiple_of(8));
    for c in (0..block).step_by(8) {
        let mut acc = _mm512_setzero_pd();
        for (i, &r) in inv.iter().enumerate() {
            let yv = _mm512_loadu_epi64(y.as_ptr().add(i * block + c) as *const i64);
            acc = _mm512_fmadd_pd(_mm512_cvtepu64_pd(yv), _mm512_set1_pd(r), acc);
        }
        let rounded =
            _mm512_roundscale_pd::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(acc);
        _mm512_storeu_epi64(
            u.as_mut_ptr().add(c) as *mut i64,
            _mm512_cvtpd_epu64(rounded),
        );
    }
}

/// out[c] = sum_i y_i[c] * w[i] mod p for a block: `y` holds `w.len()` rows of `out.len()` words
/// (limb-major), each below 2^52; `w[i] < p < 2^51`, `ws[i] = shoup52(w[i], p)`; `steps` = T + 1 where
/// 2 w.len() <= 2^(T+1) bounds the lazy sum by p 2^(T+1).
///
/// # Safety
/// As `scale_block`; `y.len() == w.len() * out.len()`, `ws.len() == w.len()`, `out.len()` a multiple of 8,
/// and 2 w.len() p < 2^64.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
pub unsafe fn dot_block(y: &[u64], w: &[u64], ws: &[u64], p: u64, steps: u32, out: &mut [u64]) {
    let block = out.len();
    let k = w.len();
    assert!(y.len() == k * block && ws.len() == k && block.is_multiple_of(8));
    let pv = _mm512_set1_epi64(p as i64);
    // Four independent vectors per pass keep the multiply-add unit busy across the k-term chains.
    let mut c = 0;
    while c + 32 <= block {
        let (mut a0, mut a1, mut a2, mut a3) = (
            _mm512_setzero_si512(),
            _mm512_setzero_si512(),
            _mm512_setzero_si512(),
            _mm512_setzero_si512(),
        );
        for i in 0..k {
            let wv = _mm512_set1_epi64(*w.get_unchecked(i) as i64);
            let wsv = _mm512_set1_epi64(*ws.get_unchecked(i) as i64);
            let row = y.as_ptr().add(i * block + c) as *const i64;
            a0 = _mm512_add_epi64(a0, mul_shoup52_lazy(_mm512_loadu_epi64(row), wv, wsv, pv));
            a1 = _mm512_add_epi64(
                a1,
                mul_shoup52_lazy(_mm512_loadu_epi64(row.add(8)), wv, wsv, pv),
            );
            a2 = _mm512_add_epi64(
                a2,
                mul_shoup52_lazy(_mm512_loadu_epi64(row.add(16)), wv, wsv, pv),
            );
            a3 = _mm512_add_epi64(
                a3,
                mul_shoup52_lazy(_mm512_loadu_epi64(row.add(24)), wv, wsv, pv),
            );
        }
        for (off, a) in [(0, a0), (8, a1), (16, a2), (24, a3)] {
            let r = reduce_lazy_sum(a, p, steps);
            _mm512_storeu_epi64(out.as_mut_ptr().add(c + off) as *mut i64, r);
        }
        c += 32;
    }
    while c < block {
        let mut a = _mm512_setzero_si512();
        for i in 0..k {
            let wv = _mm512_set1_epi64(*w.get_unchecked(i) as i64);
            let wsv = _mm512_set1_epi64(*ws.get_unchecked(i) as i64);
            let row = y.as_ptr().add(i * block + c) as *const i64;
            a = _mm512_add_epi64(a, mul_shoup52_lazy(_mm512_loadu_epi64(row), wv, wsv, pv));
        }
        _mm512_storeu_epi64(
            out.as_mut_ptr().add(c) as *mut i64,
            reduce_lazy_sum(a, p, steps),
        );
        c += 8;
    }
}

/// a mod p for a < p 2^steps: subtract p 2^t for t = steps-1 down to 0 where it does not wrap.
#[inline(always)]
unsafe fn reduce_lazy_sum(mut a: __m512i, p: u64, steps: u32) -> __m512i {
    for t in (0..steps).rev() {
        a = sub_if_ge(a, _mm512_set1_epi64((p << t) as i64));
    }
    a
}

/// Constants of `inner_product_limb` for one prime p: c = 2^52 mod p and the Shoup companions of c and 1.
#[derive(Clone, Copy, Debug)]
pub struct FoldConsts {
    p: u64,
    c: u64,
    c_shoup: u64,
    one_shoup: u64,
}

impl FoldConsts {
    pub fn new(p: u64) -> Self {
        let c = ((1u128 << 52) % p as u128) as u64;
        Self {
            p,
            c,
            c_shoup: shoup52(c, p),
            one_shoup: shoup52(1, p),
        }
    }
}

/// hi 2^52 + lo mod p, for hi < 2^52 - 2^12 and any lo: both parts by a lazy Shoup product, then two
/// conditional subtractions.
#[inline(always)]
unsafe fn fold(hi: __m512i, lo: __m512i, k: &FoldConsts) -> __m512i {
    let pv = _mm512_set1_epi64(k.p as i64);
    let hi = _mm512_add_epi64(hi, _mm512_srli_epi64::<52>(lo));
    let lo = _mm512_and_si512(lo, _mm512_set1_epi64(MASK52));
    let r = _mm512_add_epi64(
        mul_shoup52_lazy(
            hi,
            _mm512_set1_epi64(k.c as i64),
            _mm512_set1_epi64(k.c_shoup as i64),
            pv,
        ),
        mul_shoup52_lazy(
            lo,
            _mm512_set1_epi64(1),
            _mm512_set1_epi64(k.one_shoup as i64),
            pv,
        ),
    );
    let r = sub_if_ge(r, _mm512_set1_epi64((2 * k.p) as i64));
    sub_if_ge(r, pv)
}

/// Whether `inner_product_limb` may sum `digits` products of residues below p unreduced: the high halves
/// (plus the carries out of the low sums) must stay below 2^52 for `fold`, and p below 2^51.
pub fn inner_product_fits(digits: usize, p: u64) -> bool {
    let d = digits as u128;
    p < 1 << 51 && d * ((p as u128 * p as u128) >> 52) + d < 1 << 52
}

/// One limb of the key inner product: o0 = sum_d x_d * b_d, o1 = sum_d x_d * a_d mod p, with x_d read
/// through `perm` (x_d[perm[c]]) if given. Products are split into 52-bit halves (madd52lo/hi) and summed
/// unreduced: with D digits the high sums stay below D 2^48, so one `fold` per output suffices.
///
/// # Safety
/// As `scale_block`; all slices of length `o0.len()` (a multiple of 8; `perm` indexes below the digits'
/// length), `inner_product_fits(digits, p)`, every residue below p.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
pub unsafe fn inner_product_limb(
    xs: &[&[u64]],
    bs: &[&[u64]],
    as_: &[&[u64]],
    perm: Option<&[u32]>,
    k: &FoldConsts,
    o0: &mut [u64],
    o1: &mut [u64],
) {
    assert!(inner_product_fits(xs.len(), k.p));
    inner_product_core(xs, bs, as_, perm, None, k, o0, o1);
}

/// `inner_product_limb` without a permutation, plus w (t0, t1) as one more term of each output:
/// o0 = sum_d x_d b_d + w t0, o1 = sum_d x_d a_d + w t1 mod p (mul_relin_rescale's P times the tensor's
/// (d_0, d_1), summed with the key inner product instead of in a separate pass).
///
/// # Safety
/// As `inner_product_limb`; t0, t1 of the outputs' length, residues below p, w < p, and
/// `inner_product_fits(digits + 1, p)`.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
#[expect(
    clippy::too_many_arguments,
    reason = "the digits, the key halves, the lifted pair and the outputs of one limb"
)]
pub unsafe fn inner_product_limb_lifted(
    xs: &[&[u64]],
    bs: &[&[u64]],
    as_: &[&[u64]],
    t0: &[u64],
    t1: &[u64],
    w: u64,
    k: &FoldConsts,
    o0: &mut [u64],
    o1: &mut [u64],
) {
    assert!(
        inner_product_fits(xs.len() + 1, k.p)
            && w < k.p
            && t0.len() == o0.len()
            && t1.len() == o0.len()
    );
    inner_product_core(xs, bs, as_, None, Some((t0, t1, w)), k, o0, o1);
}

#[inline(always)]
#[expect(
    clippy::too_many_arguments,
    reason = "shared body of the two kernels above"
)]
unsafe fn inner_product_core(
    xs: &[&[u64]],
    bs: &[&[u64]],
    as_: &[&[u64]],
    perm: Option<&[u32]>,
    lift: Option<(&[u64], &[u64], u64)>,
    k: &FoldConsts,
    o0: &mut [u64],
    o1: &mut [u64],
) {
    let n = o0.len();
    let digits = xs.len();
    assert!(
        bs.len() == digits
            && as_.len() == digits
            && o1.len() == n
            && n.is_multiple_of(8)
            && xs.iter().chain(bs).chain(as_).all(|s| s.len() == n)
            && perm.is_none_or(|p| p.len() == n && p.iter().all(|&i| (i as usize) < n))
    );
    let lift_w = lift.map(|(_, _, w)| _mm512_set1_epi64(w as i64));
    for c in (0..n).step_by(8) {
        let zero = _mm512_setzero_si512();
        let (mut lo0, mut hi0, mut lo1, mut hi1) = (zero, zero, zero, zero);
        let idx = perm.map(|p| _mm256_loadu_si256(p.as_ptr().add(c) as *const __m256i));
        for d in 0..digits {
            let x = match idx {
                Some(idx) => {
                    _mm512_i32gather_epi64::<8>(idx, xs.get_unchecked(d).as_ptr() as *const i64)
                }
                None => _mm512_loadu_epi64(xs.get_unchecked(d).as_ptr().add(c) as *const i64),
            };
            let b = _mm512_loadu_epi64(bs.get_unchecked(d).as_ptr().add(c) as *const i64);
            let a = _mm512_loadu_epi64(as_.get_unchecked(d).as_ptr().add(c) as *const i64);
            lo0 = _mm512_madd52lo_epu64(lo0, x, b);
            hi0 = _mm512_madd52hi_epu64(hi0, x, b);
            lo1 = _mm512_madd52lo_epu64(lo1, x, a);
            hi1 = _mm512_madd52hi_epu64(hi1, x, a);
        }
        if let (Some((t0, t1, _)), Some(w)) = (lift, lift_w) {
            let t0v = _mm512_loadu_epi64(t0.as_ptr().add(c) as *const i64);
            let t1v = _mm512_loadu_epi64(t1.as_ptr().add(c) as *const i64);
            lo0 = _mm512_madd52lo_epu64(lo0, t0v, w);
            hi0 = _mm512_madd52hi_epu64(hi0, t0v, w);
            lo1 = _mm512_madd52lo_epu64(lo1, t1v, w);
            hi1 = _mm512_madd52hi_epu64(hi1, t1v, w);
        }
        _mm512_storeu_epi64(o0.as_mut_ptr().add(c) as *mut i64, fold(hi0, lo0, k));
        _mm512_storeu_epi64(o1.as_mut_ptr().add(c) as *mut i64, fold(hi1, lo1, k));
    }
}

/// One limb of the tensor product of (x0, x1) and (y0, y1): o0 = x0 y0, o1 = x0 y1 + x1 y0, o2 = x1 y1
/// mod p, each from unreduced 52-bit halves and one `fold`.
///
/// # Safety
/// As `scale_block`; all slices of one length, a multiple of 8; `inner_product_fits(2, p)`; residues < p.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
#[expect(
    clippy::too_many_arguments,
    reason = "the four inputs and three outputs of one limb"
)]
pub unsafe fn tensor_limb(
    x0: &[u64],
    x1: &[u64],
    y0: &[u64],
    y1: &[u64],
    k: &FoldConsts,
    o0: &mut [u64],
    o1: &mut [u64],
    o2: &mut [u64],
) {
    let n = o0.len();
    assert!(
        inner_product_fits(2, k.p)
            && n.is_multiple_of(8)
            && [x0, x1, y0, y1].iter().all(|s| s.len() == n)
            && o1.len() == n
            && o2.len() == n
    );
    let zero = _mm512_setzero_si512();
    for c in (0..n).step_by(8) {
        let a0 = _mm512_loadu_epi64(x0.as_ptr().add(c) as *const i64);
        let a1 = _mm512_loadu_epi64(x1.as_ptr().add(c) as *const i64);
        let b0 = _mm512_loadu_epi64(y0.as_ptr().add(c) as *const i64);
        let b1 = _mm512_loadu_epi64(y1.as_ptr().add(c) as *const i64);
        let r0 = fold(
            _mm512_madd52hi_epu64(zero, a0, b0),
            _mm512_madd52lo_epu64(zero, a0, b0),
            k,
        );
        let r1 = fold(
            _mm512_madd52hi_epu64(_mm512_madd52hi_epu64(zero, a0, b1), a1, b0),
            _mm512_madd52lo_epu64(_mm512_madd52lo_epu64(zero, a0, b1), a1, b0),
            k,
        );
        let r2 = fold(
            _mm512_madd52hi_epu64(zero, a1, b1),
            _mm512_madd52lo_epu64(zero, a1, b1),
            k,
        );
        _mm512_storeu_epi64(o0.as_mut_ptr().add(c) as *mut i64, r0);
        _mm512_storeu_epi64(o1.as_mut_ptr().add(c) as *mut i64, r1);
        _mm512_storeu_epi64(o2.as_mut_ptr().add(c) as *mut i64, r2);
    }
}

/// o[c] = (a[c] - o[c]) * w mod p, in place over `o` (ModDown's and the rescale's last step: the
/// difference with the converted part, times the inverse of the dropped modulus). a, o < p < 2^51;
/// `ws = shoup52(w, p)`. Equal to the scalar `mul_shoup(sub(a, o), w)` (both fully reduced).
///
/// # Safety
/// As `scale_block`; `a.len() == o.len()`, a multiple of 8; every residue below p.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
pub unsafe fn sub_mul_const_limb(a: &[u64], o: &mut [u64], w: u64, ws: u64, p: u64) {
    assert!(a.len() == o.len() && o.len().is_multiple_of(8) && p < 1 << 51 && w < p);
    let (wv, wsv, pv) = (
        _mm512_set1_epi64(w as i64),
        _mm512_set1_epi64(ws as i64),
        _mm512_set1_epi64(p as i64),
    );
    for c in (0..o.len()).step_by(8) {
        let av = _mm512_loadu_epi64(a.as_ptr().add(c) as *const i64);
        let ov = _mm512_loadu_epi64(o.as_ptr().add(c) as *const i64);
        // a - o + p in [1, 2p) < 2^52.
        let d = _mm512_sub_epi64(_mm512_add_epi64(av, pv), ov);
        let r = sub_if_ge(mul_shoup52_lazy(d, wv, wsv, pv), pv);
        _mm512_storeu_epi64(o.as_mut_ptr().add(c) as *mut i64, r);
    }
}

/// x[c] = (x[c] + y[c] * w) mod p, in place (x + P y on a q limb). x, y < p < 2^51; `ws = shoup52(w, p)`.
///
/// # Safety
/// As `scale_block`; `x.len() == y.len()`, a multiple of 8; every residue below p.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
pub unsafe fn mul_add_const_limb(x: &mut [u64], y: &[u64], w: u64, ws: u64, p: u64) {
    assert!(x.len() == y.len() && x.len().is_multiple_of(8) && p < 1 << 51 && w < p);
    let (wv, wsv, pv) = (
        _mm512_set1_epi64(w as i64),
        _mm512_set1_epi64(ws as i64),
        _mm512_set1_epi64(p as i64),
    );
    let p2 = _mm512_set1_epi64((2 * p) as i64);
    for c in (0..x.len()).step_by(8) {
        let xv = _mm512_loadu_epi64(x.as_ptr().add(c) as *const i64);
        let yv = _mm512_loadu_epi64(y.as_ptr().add(c) as *const i64);
        // [0, 2p) + [0, p) = [0, 3p).
        let r = _mm512_add_epi64(mul_shoup52_lazy(yv, wv, wsv, pv), xv);
        let r = sub_if_ge(sub_if_ge(r, p2), pv);
        _mm512_storeu_epi64(x.as_mut_ptr().add(c) as *mut i64, r);
    }
}

/// out[c] = src[perm[c]] (an automorphism in NTT form), by 8-lane gathers.
///
/// # Safety
/// As `scale_block`; `perm.len() == out.len()`, a multiple of 8, every index below `src.len()`.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
pub unsafe fn permute_limb(src: &[u64], perm: &[u32], out: &mut [u64]) {
    assert!(
        perm.len() == out.len()
            && out.len().is_multiple_of(8)
            && perm.iter().all(|&i| (i as usize) < src.len())
    );
    for c in (0..out.len()).step_by(8) {
        let idx = _mm256_loadu_si256(perm.as_ptr().add(c) as *const __m256i);
        let x = _mm512_i32gather_epi64::<8>(idx, src.as_ptr() as *const i64);
        _mm512_storeu_epi64(out.as_mut_ptr().add(c) as *mut i64, x);
    }
}

/// o[c] = (o[c] + src[perm[c]]) mod p: adds the automorphic image of `src` (NTT form).
///
/// # Safety
/// As `permute_limb`; residues below p < 2^63.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
pub unsafe fn permute_add_limb(src: &[u64], perm: &[u32], o: &mut [u64], p: u64) {
    assert!(
        perm.len() == o.len()
            && o.len().is_multiple_of(8)
            && p < 1 << 63
            && perm.iter().all(|&i| (i as usize) < src.len())
    );
    let pv = _mm512_set1_epi64(p as i64);
    for c in (0..o.len()).step_by(8) {
        let idx = _mm256_loadu_si256(perm.as_ptr().add(c) as *const __m256i);
        let x = _mm512_i32gather_epi64::<8>(idx, src.as_ptr() as *const i64);
        let ov = _mm512_loadu_epi64(o.as_ptr().add(c) as *const i64);
        let r = sub_if_ge(_mm512_add_epi64(ov, x), pv);
        _mm512_storeu_epi64(o.as_mut_ptr().add(c) as *mut i64, r);
    }
}

/// Whether `dot_block_fold` may sum `k` products y w (y < max_y, w < p) as unreduced 52-bit halves: the
/// high sum plus the low sums' carries must stay below 2^52 for `fold`, and p below 2^51.
pub fn dot_fold_fits(k: usize, max_y: u64, p: u64) -> bool {
    let k = k as u128;
    p < 1 << 51
        && max_y < 1 << 52
        && k < 1 << 12
        && k * ((max_y as u128 * p as u128) >> 52) + k < (1 << 52) - (1 << 12)
}

/// out[c] = sum_i y_i[c] * w[i] mod p for a block, as `dot_block`, but each product is split into its
/// 52-bit halves (madd52lo/hi, two multiply-adds per term instead of the lazy Shoup product's three) and
/// the sums are folded once per output (`fold`). Same residues as `dot_block` (both fully reduced).
///
/// # Safety
/// As `scale_block`; `y.len() == w.len() * out.len()`, `out.len()` a multiple of 8, every y below the
/// `max_y` and every w below the p of a `dot_fold_fits(w.len(), max_y, p)` that holds.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
pub unsafe fn dot_block_fold(y: &[u64], w: &[u64], k: &FoldConsts, out: &mut [u64]) {
    let block = out.len();
    let terms = w.len();
    assert!(y.len() == terms * block && block.is_multiple_of(8) && w.iter().all(|&x| x < k.p));
    let zero = _mm512_setzero_si512();
    let mut c = 0;
    while c + 32 <= block {
        let (mut l0, mut l1, mut l2, mut l3) = (zero, zero, zero, zero);
        let (mut h0, mut h1, mut h2, mut h3) = (zero, zero, zero, zero);
        for i in 0..terms {
            let wv = _mm512_set1_epi64(*w.get_unchecked(i) as i64);
            let row = y.as_ptr().add(i * block + c) as *const i64;
            let (y0, y1, y2, y3) = (
                _mm512_loadu_epi64(row),
                _mm512_loadu_epi64(row.add(8)),
                _mm512_loadu_epi64(row.add(16)),
                _mm512_loadu_epi64(row.add(24)),
            );
            l0 = _mm512_madd52lo_epu64(l0, y0, wv);
            h0 = _mm512_madd52hi_epu64(h0, y0, wv);
            l1 = _mm512_madd52lo_epu64(l1, y1, wv);
            h1 = _mm512_madd52hi_epu64(h1, y1, wv);
            l2 = _mm512_madd52lo_epu64(l2, y2, wv);
            h2 = _mm512_madd52hi_epu64(h2, y2, wv);
            l3 = _mm512_madd52lo_epu64(l3, y3, wv);
            h3 = _mm512_madd52hi_epu64(h3, y3, wv);
        }
        for (off, h, l) in [(0, h0, l0), (8, h1, l1), (16, h2, l2), (24, h3, l3)] {
            _mm512_storeu_epi64(out.as_mut_ptr().add(c + off) as *mut i64, fold(h, l, k));
        }
        c += 32;
    }
    while c < block {
        let (mut l, mut h) = (zero, zero);
        for i in 0..terms {
            let wv = _mm512_set1_epi64(*w.get_unchecked(i) as i64);
            let yv = _mm512_loadu_epi64(y.as_ptr().add(i * block + c) as *const i64);
            l = _mm512_madd52lo_epu64(l, yv, wv);
            h = _mm512_madd52hi_epu64(h, yv, wv);
        }
        _mm512_storeu_epi64(out.as_mut_ptr().add(c) as *mut i64, fold(h, l, k));
        c += 8;
    }
}

/// Whether `dot_block_wide` may sum `k` products y w (y < max_y, w < p) for a target p that the folded
/// product does not serve (p at or above 2^51, e.g. P's 60-bit primes in ModUp): rows below 2^52 (the
/// multiplier's width), p below 2^60 (the constants' high halves below 2^8) and a sum below p 2^64 for
/// the REDC (k 2^52 p < p 2^64).
pub fn dot_wide_fits(k: usize, max_y: u64, p: u64) -> bool {
    p < 1 << 60 && max_y < 1 << 52 && k < 1 << 11
}

/// Whether `dot_block_wide` needs the fourth product per term: y w_hi (w_hi < 2^(bits(p) - 52)) must fit
/// 52 bits for its low half alone to be exact.
pub fn dot_wide_needs_high(max_y: u64, max_w_hi: u64) -> bool {
    (max_y as u128) * (max_w_hi as u128) >= 1 << 52
}

/// out[c] = sum_i y_i[c] * w[i] mod p for a block, for a target p below 2^60 and rows y below 2^52:
/// each constant, in Montgomery form w' = w 2^64 mod p, is cut into w'_lo = w' mod 2^52 and w'_hi =
/// w' >> 52 < 2^8, and the products are summed as 52-bit pieces, A = sum lo52(y w'_lo) (weight 1),
/// B = sum hi52(y w'_lo) + lo52(y w'_hi) (weight 2^52) and, with `HIGH`, C = sum hi52(y w'_hi) (weight
/// 2^104; without it y w'_hi < 2^52 by `dot_wide_needs_high`). One REDC of T = A + 2^52 B + 2^104 C
/// (below k 2^52 p < p 2^64) gives sum y_i w_i mod p, fully reduced: the residue `dot_block_split` gives,
/// with three or four 52-bit multiply-adds per term instead of four 32-bit products and four additions.
///
/// # Safety
/// As `scale_block`; `y.len() == w_lo.len() * out.len()`, `w_hi.len() == w_lo.len()`, `out.len()` a
/// multiple of 8; rows below 2^52, w_lo below 2^52, w_hi below 2^8, `w_lo.len() < 2^11`, and (without
/// `HIGH`) every y w_hi below 2^52; `k` built for p < 2^60.
#[target_feature(enable = "avx512f,avx512dq,avx512ifma")]
pub unsafe fn dot_block_wide<const HIGH: bool>(
    y: &[u64],
    w_lo: &[u64],
    w_hi: &[u64],
    k: &crate::ring::avx512::RedcConsts,
    out: &mut [u64],
) {
    let block = out.len();
    let terms = w_lo.len();
    assert!(
        y.len() == terms * block
            && w_hi.len() == terms
            && block.is_multiple_of(8)
            && terms < 1 << 11
            && w_lo.iter().all(|&w| w < 1 << 52)
            && w_hi.iter().all(|&w| w < 1 << 8)
    );
    let zero = _mm512_setzero_si512();
    // T = A + 2^52 B + 2^104 C as hi 2^64 + lo, then the REDC.
    let finish = |a: __m512i, b: __m512i, c: __m512i| -> __m512i {
        // A < k 2^52 and B < 2k 2^52 (k < 2^11): no overflow; lo = A + (B mod 2^12) 2^52 carries at most
        // once.
        let lo = _mm512_add_epi64(a, _mm512_slli_epi64::<52>(b));
        let carry = _mm512_cmplt_epu64_mask(lo, a);
        let hi = _mm512_add_epi64(_mm512_srli_epi64::<12>(b), _mm512_slli_epi64::<40>(c));
        let hi = _mm512_mask_add_epi64(hi, carry, hi, _mm512_set1_epi64(1));
        crate::ring::avx512::redc128(lo, hi, k)
    };
    let mut c = 0;
    while c + 32 <= block {
        let mut a = [zero; 4];
        let mut b = [zero; 4];
        let mut h = [zero; 4];
        for i in 0..terms {
            let wl = _mm512_set1_epi64(*w_lo.get_unchecked(i) as i64);
            let wh = _mm512_set1_epi64(*w_hi.get_unchecked(i) as i64);
            let row = y.as_ptr().add(i * block + c) as *const i64;
            for v in 0..4 {
                let yv = _mm512_loadu_epi64(row.add(8 * v));
                a[v] = _mm512_madd52lo_epu64(a[v], yv, wl);
                b[v] = _mm512_madd52hi_epu64(b[v], yv, wl);
                b[v] = _mm512_madd52lo_epu64(b[v], yv, wh);
                if HIGH {
                    h[v] = _mm512_madd52hi_epu64(h[v], yv, wh);
                }
            }
        }
        for v in 0..4 {
            _mm512_storeu_epi64(
                out.as_mut_ptr().add(c + 8 * v) as *mut i64,
                finish(a[v], b[v], h[v]),
            );
        }
        c += 32;
    }
    while c < block {
        let (mut a, mut b, mut h) = (zero, zero, zero);
        for i in 0..terms {
            let wl = _mm512_set1_epi64(*w_lo.get_unchecked(i) as i64);
            let wh = _mm512_set1_epi64(*w_hi.get_unchecked(i) as i64);
            let yv = _mm512_loadu_epi64(y.as_ptr().add(i * block + c) as *const i64);
            a = _mm512_madd52lo_epu64(a, yv, wl);
            b = _mm512_madd52hi_epu64(b, yv, wl);
            b = _mm512_madd52lo_epu64(b, yv, wh);
            if HIGH {
                h = _mm512_madd52hi_epu64(h, yv, wh);
            }
        }
        _mm512_storeu_epi64(out.as_mut_ptr().add(c) as *mut i64, finish(a, b, h));
        c += 8;
    }
}
