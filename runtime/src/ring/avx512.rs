//! AVX-512 (F + DQ) kernels for primes of any size the ring uses (below 2^62), without IFMA's 52-bit
//! operand limit: the bootstrap's 60-bit primes (EvalMod, CoeffsToSlots and every special prime) took
//! scalar paths before.
//!
//! Products come from 32-bit partial multiplies (`_mm512_mul_epu32`, two per cycle): `mul_wide` gives
//! the 128-bit product of two 64-bit lanes from four of them. Every kernel reproduces the scalar
//! arithmetic of `Modulus` step for step (the same Barrett quotient estimate, the same Shoup quotient,
//! the same corrections), so the results are the scalar path's residues bit for bit; proptests in
//! `limbs.rs` and `basis.rs` check it.
//!
//! Unsafe: the intrinsics need the CPU features, which the callers check at run time (`available`), and
//! the loads and stores go through pointers into slices whose lengths the safe wrappers assert.
#![expect(
    unsafe_code,
    reason = "std::arch AVX-512 intrinsics behind a run-time feature check"
)]

use std::arch::x86_64::*;

use crate::ring::limbs::Pointwise;

/// Whether this CPU has the features the kernels need (AVX-512 F and DQ).
pub fn available() -> bool {
    is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512dq")
}

/// x - m where that does not wrap, else x (lane-wise, unsigned).
#[inline(always)]
pub(crate) unsafe fn sub_if_ge(x: __m512i, m: __m512i) -> __m512i {
    _mm512_min_epu64(x, _mm512_sub_epi64(x, m))
}

/// (high, low) 64-bit words of the 128-bit products a * b, lane-wise.
#[inline(always)]
pub(crate) unsafe fn mul_wide(a: __m512i, b: __m512i) -> (__m512i, __m512i) {
    let mask = _mm512_set1_epi64(0xffff_ffff);
    let a_hi = _mm512_srli_epi64::<32>(a);
    let b_hi = _mm512_srli_epi64::<32>(b);
    let ll = _mm512_mul_epu32(a, b);
    let lh = _mm512_mul_epu32(a, b_hi);
    let hl = _mm512_mul_epu32(a_hi, b);
    let hh = _mm512_mul_epu32(a_hi, b_hi);
    // The middle column (below 3 2^32) carries into the high word.
    let mid = _mm512_add_epi64(
        _mm512_add_epi64(_mm512_srli_epi64::<32>(ll), _mm512_and_si512(lh, mask)),
        _mm512_and_si512(hl, mask),
    );
    let hi = _mm512_add_epi64(
        _mm512_add_epi64(hh, _mm512_srli_epi64::<32>(lh)),
        _mm512_add_epi64(_mm512_srli_epi64::<32>(hl), _mm512_srli_epi64::<32>(mid)),
    );
    let lo = _mm512_or_si512(_mm512_and_si512(ll, mask), _mm512_slli_epi64::<32>(mid));
    (hi, lo)
}

/// The high 64-bit words of a * b, lane-wise.
#[inline(always)]
pub(crate) unsafe fn mul_hi(a: __m512i, b: __m512i) -> __m512i {
    mul_wide(a, b).0
}

/// [±magnitude]_q, lane-wise: one-word Barrett of `magnitude` by q (`rv` = `Modulus::reduce_const`),
/// negated in the lanes of `negative`. q - r is q only for r = 0, which stays 0.
#[inline(always)]
unsafe fn reduce_with_sign(
    magnitude: __m512i,
    negative: __mmask8,
    qv: __m512i,
    rv: __m512i,
) -> __m512i {
    let quot = mul_hi(magnitude, rv);
    let r = sub_if_ge(
        _mm512_sub_epi64(magnitude, _mm512_mullo_epi64(quot, qv)),
        qv,
    );
    let negated = sub_if_ge(_mm512_sub_epi64(qv, r), qv);
    _mm512_mask_mov_epi64(r, negative, negated)
}

/// The constants of `Modulus::mul`'s Barrett reduction, broadcast.
#[derive(Clone, Copy)]
pub(crate) struct BarrettVec {
    q: __m512i,
    mu: __m512i,
    /// Shift counts: bits - 1, 65 - bits, bits + 1, 63 - bits.
    s_t_lo: __m512i,
    s_t_hi: __m512i,
    s_quot_lo: __m512i,
    s_quot_hi: __m512i,
}

impl BarrettVec {
    /// From q and `Modulus::barrett_consts` (bits of q, floor(2^(2 bits) / q)); q below 2^62.
    #[inline(always)]
    pub(crate) unsafe fn new(q: u64, bits: u32, mu: u64) -> Self {
        let b = bits as i64;
        Self {
            q: _mm512_set1_epi64(q as i64),
            mu: _mm512_set1_epi64(mu as i64),
            s_t_lo: _mm512_set1_epi64(b - 1),
            s_t_hi: _mm512_set1_epi64(65 - b),
            s_quot_lo: _mm512_set1_epi64(b + 1),
            s_quot_hi: _mm512_set1_epi64(63 - b),
        }
    }

    /// x mod q for x = hi 2^64 + lo below q^2, as `Modulus::mul` reduces a product: the quotient of
    /// (x >> (bits - 1)) mu >> (bits + 1), then two conditional subtractions. With `extra` = true, one
    /// more (2q) step first, for x below 2 q^2 (`Modulus::reduce_u128` of a two-product sum gives the
    /// same residue: both are fully reduced).
    #[inline(always)]
    unsafe fn reduce(&self, hi: __m512i, lo: __m512i, extra: bool) -> __m512i {
        let t = _mm512_or_si512(
            _mm512_sllv_epi64(hi, self.s_t_hi),
            _mm512_srlv_epi64(lo, self.s_t_lo),
        );
        let (th, tl) = mul_wide(t, self.mu);
        let quot = _mm512_or_si512(
            _mm512_sllv_epi64(th, self.s_quot_hi),
            _mm512_srlv_epi64(tl, self.s_quot_lo),
        );
        let mut r = _mm512_sub_epi64(lo, _mm512_mullo_epi64(quot, self.q));
        if extra {
            r = sub_if_ge(r, _mm512_add_epi64(self.q, self.q));
        }
        r = sub_if_ge(r, self.q);
        sub_if_ge(r, self.q)
    }
}

/// out[c] = a[c] op b[c] mod q for `len` words; `out` may be `a` or `b`. Residues below q < 2^62.
///
/// # Safety
/// The CPU has the features of `available`; the pointers are valid for `len` words; `len` is a
/// multiple of 8; (bits, mu) = `Modulus::barrett_consts` of q.
#[target_feature(enable = "avx512f,avx512dq")]
#[expect(
    clippy::too_many_arguments,
    reason = "the operation, three pointers, the length and the modulus with its Barrett constants"
)]
pub unsafe fn pointwise_raw(
    op: Pointwise,
    a: *const u64,
    b: *const u64,
    out: *mut u64,
    len: usize,
    q: u64,
    bits: u32,
    mu: u64,
) {
    debug_assert!(len.is_multiple_of(8));
    let qv = _mm512_set1_epi64(q as i64);
    let barrett = BarrettVec::new(q, bits, mu);
    for c in (0..len).step_by(8) {
        let x = _mm512_loadu_epi64(a.add(c) as *const i64);
        let y = _mm512_loadu_epi64(b.add(c) as *const i64);
        let r = match op {
            Pointwise::Add => sub_if_ge(_mm512_add_epi64(x, y), qv),
            // a - b + q in [1, 2q).
            Pointwise::Sub => sub_if_ge(_mm512_sub_epi64(_mm512_add_epi64(x, qv), y), qv),
            Pointwise::Mul => {
                let (hi, lo) = mul_wide(x, y);
                barrett.reduce(hi, lo, false)
            }
        };
        _mm512_storeu_epi64(out.add(c) as *mut i64, r);
    }
}

/// out[c] = -a[c] mod q (0 stays 0); `out` may be `a`.
///
/// # Safety
/// As `pointwise_raw`.
#[target_feature(enable = "avx512f,avx512dq")]
pub unsafe fn neg_raw(a: *const u64, out: *mut u64, len: usize, q: u64) {
    debug_assert!(len.is_multiple_of(8));
    let qv = _mm512_set1_epi64(q as i64);
    for c in (0..len).step_by(8) {
        let x = _mm512_loadu_epi64(a.add(c) as *const i64);
        // q - x lies in (0, q] and is q only for x = 0.
        let r = sub_if_ge(_mm512_sub_epi64(qv, x), qv);
        _mm512_storeu_epi64(out.add(c) as *mut i64, r);
    }
}

/// out[c] = a[c] * w mod q by Shoup's method (w' = floor(w 2^64 / q)), as `Modulus::mul_shoup`
/// (any a below 2^64, result below q); `out` may be `a`.
///
/// # Safety
/// As `pointwise_raw`; w < q < 2^63.
#[target_feature(enable = "avx512f,avx512dq")]
pub unsafe fn mul_shoup_raw(a: *const u64, out: *mut u64, len: usize, w: u64, ws: u64, q: u64) {
    debug_assert!(len.is_multiple_of(8));
    let (wv, wsv, qv) = (
        _mm512_set1_epi64(w as i64),
        _mm512_set1_epi64(ws as i64),
        _mm512_set1_epi64(q as i64),
    );
    for c in (0..len).step_by(8) {
        let x = _mm512_loadu_epi64(a.add(c) as *const i64);
        let r = sub_if_ge(mul_shoup_lazy(x, wv, wsv, qv), qv);
        _mm512_storeu_epi64(out.add(c) as *mut i64, r);
    }
}

/// a * w mod q up to one q (in [0, 2q)): `Modulus::mul_shoup_lazy`, lane-wise.
#[inline(always)]
pub(crate) unsafe fn mul_shoup_lazy(a: __m512i, w: __m512i, ws: __m512i, q: __m512i) -> __m512i {
    let quot = mul_hi(a, ws);
    _mm512_sub_epi64(_mm512_mullo_epi64(a, w), _mm512_mullo_epi64(quot, q))
}

/// One limb of the tensor product, as the scalar path computes it: o0 = x0 y0, o2 = x1 y1 (Barrett of a
/// product) and o1 = x0 y1 + x1 y0 mod q, all fully reduced.
///
/// # Safety
/// As `pointwise_raw`; all slices of one length, a multiple of 8; residues below q < 2^62.
#[target_feature(enable = "avx512f,avx512dq")]
#[expect(
    clippy::too_many_arguments,
    reason = "the four inputs, three outputs and the modulus of one limb"
)]
pub unsafe fn tensor_limb(
    x0: &[u64],
    x1: &[u64],
    y0: &[u64],
    y1: &[u64],
    q: u64,
    bits: u32,
    mu: u64,
    o: [&mut [u64]; 3],
) {
    let n = x0.len();
    assert!(
        n.is_multiple_of(8)
            && [x1, y0, y1].iter().all(|s| s.len() == n)
            && o.iter().all(|s| s.len() == n)
            && q < 1 << 62
    );
    let [o0, o1, o2] = o;
    let barrett = BarrettVec::new(q, bits, mu);
    let ld = |s: &[u64], c: usize| _mm512_loadu_epi64(s.as_ptr().add(c) as *const i64);
    for c in (0..n).step_by(8) {
        let (a0, a1, b0, b1) = (ld(x0, c), ld(x1, c), ld(y0, c), ld(y1, c));
        let (h, l) = mul_wide(a0, b0);
        _mm512_storeu_epi64(
            o0.as_mut_ptr().add(c) as *mut i64,
            barrett.reduce(h, l, false),
        );
        let (h, l) = mul_wide(a1, b1);
        _mm512_storeu_epi64(
            o2.as_mut_ptr().add(c) as *mut i64,
            barrett.reduce(h, l, false),
        );
        // x0 y1 + x1 y0 < 2 q^2 < 2^125: a 128-bit sum with the carry of the low words.
        let (h0, l0) = mul_wide(a0, b1);
        let (h1, l1) = mul_wide(a1, b0);
        let lo = _mm512_add_epi64(l0, l1);
        let carry = _mm512_cmplt_epu64_mask(lo, l0);
        let hi = _mm512_mask_add_epi64(
            _mm512_add_epi64(h0, h1),
            carry,
            _mm512_add_epi64(h0, h1),
            _mm512_set1_epi64(1),
        );
        _mm512_storeu_epi64(
            o1.as_mut_ptr().add(c) as *mut i64,
            barrett.reduce(hi, lo, true),
        );
    }
}

/// out[c] = [centre(src[c])]_q: each residue of the modulus `l` (below l < 2^62) taken to (-l/2, l/2]
/// and reduced mod q, as `q.reduce_i64(l.center(x))` (one-word Barrett with `Modulus::reduce_const`).
///
/// # Safety
/// As `pointwise_raw`; `src` and `out` of one length, a multiple of 8.
#[target_feature(enable = "avx512f,avx512dq")]
pub unsafe fn reduce_centred(src: &[u64], out: &mut [u64], l: u64, q: u64, q_reduce: u64) {
    assert!(src.len() == out.len() && out.len().is_multiple_of(8));
    let (lv, half, qv, rv) = (
        _mm512_set1_epi64(l as i64),
        _mm512_set1_epi64((l / 2) as i64),
        _mm512_set1_epi64(q as i64),
        _mm512_set1_epi64(q_reduce as i64),
    );
    for c in (0..out.len()).step_by(8) {
        let x = _mm512_loadu_epi64(src.as_ptr().add(c) as *const i64);
        // Above l/2 the centred value is -(l - x): reduce l - x and negate.
        let negative = _mm512_cmpgt_epu64_mask(x, half);
        let magnitude = _mm512_mask_sub_epi64(x, negative, lv, x);
        let r = reduce_with_sign(magnitude, negative, qv, rv);
        _mm512_storeu_epi64(out.as_mut_ptr().add(c) as *mut i64, r);
    }
}

/// Products of operands below 2^60 in 30-bit halves: x y = x0 y0 + (x0 y1 + x1 y0) 2^30 + x1 y1 2^60,
/// each partial product below 2^60, so that sums of up to `SPLIT_TERMS` products need no carries: three
/// 64-bit accumulators per lane and one `fold_split` per output (the basis conversion's and the key
/// inner product's sums at the bootstrap's 60-bit primes, where IFMA's 52-bit operands do not reach).
pub const SPLIT_TERMS: usize = 8;

/// Whether the 30-bit split kernels serve operands and a modulus below `p`.
pub fn split_fits(p: u64) -> bool {
    p < 1 << 60
}

/// Constants of `fold_split` for one modulus p < 2^60: Montgomery's REDC constants and 2^64 mod p with
/// its Shoup companion.
#[derive(Clone, Copy, Debug)]
pub struct SplitFold {
    redc: RedcConsts,
    r: u64,
    r_shoup: u64,
}

impl SplitFold {
    pub fn new(p: u64) -> Self {
        let r = ((1u128 << 64) % p as u128) as u64;
        Self {
            redc: RedcConsts::new(p),
            r,
            r_shoup: (((r as u128) << 64) / p as u128) as u64,
        }
    }
}

const MASK30: i64 = (1 << 30) - 1;

/// (x mod 2^30, x >> 30) lane-wise.
#[inline(always)]
unsafe fn split30(x: __m512i) -> (__m512i, __m512i) {
    (
        _mm512_and_si512(x, _mm512_set1_epi64(MASK30)),
        _mm512_srli_epi64::<30>(x),
    )
}

/// d += x y in split form (x = (xl, xh), y = (yl, yh), halves below 2^30).
#[inline(always)]
unsafe fn mac_split(d: &mut [__m512i; 3], xl: __m512i, xh: __m512i, yl: __m512i, yh: __m512i) {
    d[0] = _mm512_add_epi64(d[0], _mm512_mul_epu32(xl, yl));
    d[1] = _mm512_add_epi64(
        d[1],
        _mm512_add_epi64(_mm512_mul_epu32(xl, yh), _mm512_mul_epu32(xh, yl)),
    );
    d[2] = _mm512_add_epi64(d[2], _mm512_mul_epu32(xh, yh));
}

/// (d0 + d1 2^30 + d2 2^60) mod p, fully reduced, for a sum T below p 2^64 (at most `SPLIT_TERMS`
/// products of residues below p: T < 8 p^2 < p 2^64): Montgomery's REDC gives T 2^-64 mod p and one
/// Shoup product by 2^64 mod p brings back T mod p. (Until session 8, three lazy Shoup products of the
/// three accumulators: three emulated 64-bit high products and five 64-bit low ones, against two and
/// three here.) The same residue, so the kernels' outputs are unchanged.
#[inline(always)]
unsafe fn fold_split(d: [__m512i; 3], k: &SplitFold) -> __m512i {
    let pv = _mm512_set1_epi64(k.redc.p as i64);
    let t = redc_split(d, &k.redc);
    sub_if_ge(
        mul_shoup_lazy(
            t,
            _mm512_set1_epi64(k.r as i64),
            _mm512_set1_epi64(k.r_shoup as i64),
            pv,
        ),
        pv,
    )
}

/// u[c] = round(sum_i y_i[c] / q_i) for a block laid out limb-major (`y` holds `inv.len()` rows of
/// `u.len()` words), computed as the scalar conversion does: the f64 products y_i * (1/q_i) summed in
/// order without fusing, rounded half away from zero. The result is therefore the scalar path's.
///
/// # Safety
/// As `pointwise_raw`; `y.len() == inv.len() * u.len()`, `u.len()` a multiple of 8.
#[target_feature(enable = "avx512f,avx512dq")]
pub unsafe fn round_quotient_exact(y: &[u64], inv: &[f64], u: &mut [u64]) {
    let block = u.len();
    assert!(y.len() == inv.len() * block && block.is_multiple_of(8));
    for c in (0..block).step_by(8) {
        let mut acc = _mm512_setzero_pd();
        for (i, &r) in inv.iter().enumerate() {
            let yv = _mm512_loadu_epi64(y.as_ptr().add(i * block + c) as *const i64);
            acc = _mm512_add_pd(
                acc,
                _mm512_mul_pd(_mm512_cvtepu64_pd(yv), _mm512_set1_pd(r)),
            );
        }
        // f64::round of a non-negative x: trunc(x) + 1 where x - trunc(x) >= 1/2 (exact below 2^52).
        let t = _mm512_roundscale_pd::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(acc);
        let up = _mm512_cmp_pd_mask::<_CMP_GE_OQ>(_mm512_sub_pd(acc, t), _mm512_set1_pd(0.5));
        let rounded = _mm512_mask_add_pd(t, up, t, _mm512_set1_pd(1.0));
        _mm512_storeu_epi64(
            u.as_mut_ptr().add(c) as *mut i64,
            _mm512_cvtpd_epu64(rounded),
        );
    }
}

/// Montgomery constants of `redc_split` for one modulus p < 2^60: -p^-1 mod 2^64.
#[derive(Clone, Copy, Debug)]
pub struct RedcConsts {
    p: u64,
    p_neg_inv: u64,
}

impl RedcConsts {
    pub fn new(p: u64) -> Self {
        // p^-1 mod 2^64 by Newton's iteration (each step doubles the correct low bits; p odd).
        let mut inv = p;
        for _ in 0..6 {
            inv = inv.wrapping_mul(2u64.wrapping_sub(p.wrapping_mul(inv)));
        }
        Self {
            p,
            p_neg_inv: inv.wrapping_neg(),
        }
    }

    /// w 2^64 mod p: the form in which `dot_block_split` takes its constants.
    pub fn to_montgomery(&self, w: u64) -> u64 {
        (((w as u128) << 64) % self.p as u128) as u64
    }
}

/// T 2^-64 mod p, fully reduced, for T = d0 + d1 2^30 + d2 2^60 below p 2^64 (Montgomery's REDC of the
/// 128-bit T: m = T (-p^-1) mod 2^64, (T + m p) / 2^64 lies in [0, 2p)).
#[inline(always)]
unsafe fn redc_split(d: [__m512i; 3], k: &RedcConsts) -> __m512i {
    let one = _mm512_set1_epi64(1);
    let lo1 = _mm512_add_epi64(d[0], _mm512_slli_epi64::<30>(d[1]));
    let c1 = _mm512_cmplt_epu64_mask(lo1, d[0]);
    let lo = _mm512_add_epi64(lo1, _mm512_slli_epi64::<60>(d[2]));
    let c2 = _mm512_cmplt_epu64_mask(lo, lo1);
    let hi = _mm512_add_epi64(_mm512_srli_epi64::<34>(d[1]), _mm512_srli_epi64::<4>(d[2]));
    let hi = _mm512_mask_add_epi64(hi, c1, hi, one);
    let hi = _mm512_mask_add_epi64(hi, c2, hi, one);
    redc128(lo, hi, k)
}

/// T 2^-64 mod p, fully reduced, for T = hi 2^64 + lo below p 2^64 (Montgomery's REDC: m = T (-p^-1) mod
/// 2^64, (T + m p) / 2^64 lies in [0, 2p)). Shared by `redc_split` and the IFMA wide dot product
/// (`ifma::dot_block_wide`).
#[inline(always)]
pub(crate) unsafe fn redc128(lo: __m512i, hi: __m512i, k: &RedcConsts) -> __m512i {
    let one = _mm512_set1_epi64(1);
    let pv = _mm512_set1_epi64(k.p as i64);
    let m = _mm512_mullo_epi64(lo, _mm512_set1_epi64(k.p_neg_inv as i64));
    // lo + (m p mod 2^64) is 0 mod 2^64: it carries exactly when lo is not 0.
    let t = _mm512_add_epi64(hi, mul_hi(m, pv));
    let t = _mm512_mask_add_epi64(t, _mm512_test_epi64_mask(lo, lo), t, one);
    sub_if_ge(t, pv)
}

/// out[c] = sum_i y_i[c] * w[i] mod p for a block: `split` holds the 30-bit halves of `w_lo.len()` rows
/// of `out.len()` words (row 2i the low halves of y_i, row 2i + 1 the high ones, every y_i below 2^60),
/// `w_lo`/`w_hi` the halves of the constants in Montgomery form (`RedcConsts::to_montgomery` of w[i] <
/// p). Terms are summed `SPLIT_TERMS` at a time, each group reduced by one `redc_split`; two vectors of
/// coefficients per pass share the constants' broadcasts.
///
/// # Safety
/// As `pointwise_raw`; `split.len() == 2 w_lo.len() out.len()`, `w_hi.len() == w_lo.len()`, `out.len()`
/// a multiple of 8, `k` built for p < 2^60.
#[target_feature(enable = "avx512f,avx512dq")]
pub unsafe fn dot_block_split(
    split: &[u64],
    w_lo: &[u64],
    w_hi: &[u64],
    k: &RedcConsts,
    out: &mut [u64],
) {
    let block = out.len();
    let terms = w_lo.len();
    assert!(
        split.len() == 2 * terms * block
            && w_hi.len() == terms
            && block.is_multiple_of(8)
            && split_fits(k.p)
    );
    let pv = _mm512_set1_epi64(k.p as i64);
    let zero = _mm512_setzero_si512();
    let row =
        |r: usize, c: usize| _mm512_loadu_epi64(split.as_ptr().add(r * block + c) as *const i64);
    let mut c = 0;
    while c < block {
        let pair = c + 16 <= block;
        let (mut total0, mut total1) = (zero, zero);
        for start in (0..terms).step_by(SPLIT_TERMS) {
            let (mut d0, mut d1) = ([zero; 3], [zero; 3]);
            for i in start..(start + SPLIT_TERMS).min(terms) {
                let wl = _mm512_set1_epi64(*w_lo.get_unchecked(i) as i64);
                let wh = _mm512_set1_epi64(*w_hi.get_unchecked(i) as i64);
                mac_split(&mut d0, row(2 * i, c), row(2 * i + 1, c), wl, wh);
                if pair {
                    mac_split(&mut d1, row(2 * i, c + 8), row(2 * i + 1, c + 8), wl, wh);
                }
            }
            total0 = sub_if_ge(_mm512_add_epi64(total0, redc_split(d0, k)), pv);
            if pair {
                total1 = sub_if_ge(_mm512_add_epi64(total1, redc_split(d1, k)), pv);
            }
        }
        _mm512_storeu_epi64(out.as_mut_ptr().add(c) as *mut i64, total0);
        if pair {
            _mm512_storeu_epi64(out.as_mut_ptr().add(c + 8) as *mut i64, total1);
            c += 16;
        } else {
            c += 8;
        }
    }
}

/// The 30-bit halves of `y` (rows of `block` words): row i of y goes to rows 2i (low) and 2i + 1 (high).
///
/// # Safety
/// As `pointwise_raw`; `split.len() == 2 y.len()`, `block` a multiple of 8 dividing `y.len()`.
#[target_feature(enable = "avx512f,avx512dq")]
pub unsafe fn split_rows(y: &[u64], block: usize, split: &mut [u64]) {
    assert!(split.len() == 2 * y.len() && block.is_multiple_of(8) && y.len().is_multiple_of(block));
    for (i, row) in y.chunks_exact(block).enumerate() {
        for c in (0..block).step_by(8) {
            let (lo, hi) = split30(_mm512_loadu_epi64(row.as_ptr().add(c) as *const i64));
            _mm512_storeu_epi64(split.as_mut_ptr().add(2 * i * block + c) as *mut i64, lo);
            _mm512_storeu_epi64(
                split.as_mut_ptr().add((2 * i + 1) * block + c) as *mut i64,
                hi,
            );
        }
    }
}

/// One limb of the key inner product at a modulus p < 2^60: o0 = sum_d x_d b_d (+ w t0),
/// o1 = sum_d x_d a_d (+ w t1) mod p, x_d read through `perm` if given, in split form (at most
/// `SPLIT_TERMS` terms per output, lift included). Fully reduced, as the scalar path.
///
/// # Safety
/// As `pointwise_raw`; all slices of length `o0.len()`, a multiple of 8 (`perm` indexes below it),
/// residues below p, w < p, `xs.len() + lift.is_some() <= SPLIT_TERMS`, `k` built for p < 2^60.
#[target_feature(enable = "avx512f,avx512dq")]
#[expect(
    clippy::too_many_arguments,
    reason = "the digits, the key halves, the automorphism, the lifted pair and the outputs of one limb"
)]
pub unsafe fn inner_product_split_limb(
    xs: &[&[u64]],
    bs: &[&[u64]],
    as_: &[&[u64]],
    perm: Option<&[u32]>,
    lift: Option<(&[u64], &[u64], u64)>,
    k: &SplitFold,
    o0: &mut [u64],
    o1: &mut [u64],
) {
    let n = o0.len();
    let digits = xs.len();
    assert!(
        bs.len() == digits
            && as_.len() == digits
            && digits + lift.is_some() as usize <= SPLIT_TERMS
            && split_fits(k.redc.p)
            && o1.len() == n
            && n.is_multiple_of(8)
            && xs.iter().chain(bs).chain(as_).all(|s| s.len() == n)
            && perm.is_none_or(|p| p.len() == n && p.iter().all(|&i| (i as usize) < n))
            && lift.is_none_or(|(t0, t1, w)| t0.len() == n && t1.len() == n && w < k.redc.p)
    );
    let zero = _mm512_setzero_si512();
    let lift_w = lift.map(|(_, _, w)| split30(_mm512_set1_epi64(w as i64)));
    let ld = |s: &[u64], c: usize| _mm512_loadu_epi64(s.as_ptr().add(c) as *const i64);
    for c in (0..n).step_by(8) {
        let (mut d0, mut d1) = ([zero; 3], [zero; 3]);
        let idx = perm.map(|p| _mm256_loadu_si256(p.as_ptr().add(c) as *const __m256i));
        for d in 0..digits {
            let x = match idx {
                Some(idx) => {
                    _mm512_i32gather_epi64::<8>(idx, xs.get_unchecked(d).as_ptr() as *const i64)
                }
                None => ld(xs.get_unchecked(d), c),
            };
            let (xl, xh) = split30(x);
            let (bl, bh) = split30(ld(bs.get_unchecked(d), c));
            let (al, ah) = split30(ld(as_.get_unchecked(d), c));
            mac_split(&mut d0, xl, xh, bl, bh);
            mac_split(&mut d1, xl, xh, al, ah);
        }
        if let (Some((t0, t1, _)), Some((wl, wh))) = (lift, lift_w) {
            let (tl, th) = split30(ld(t0, c));
            mac_split(&mut d0, tl, th, wl, wh);
            let (tl, th) = split30(ld(t1, c));
            mac_split(&mut d1, tl, th, wl, wh);
        }
        _mm512_storeu_epi64(o0.as_mut_ptr().add(c) as *mut i64, fold_split(d0, k));
        _mm512_storeu_epi64(o1.as_mut_ptr().add(c) as *mut i64, fold_split(d1, k));
    }
}

/// o[c] = (a[c] - o[c]) * w mod q, in place over `o` (ModDown's and the rescale's last step), fully
/// reduced as the scalar `mul_shoup(sub(a, o), w)`.
///
/// # Safety
/// As `pointwise_raw`; `a` and `o` of one length, a multiple of 8; residues below q < 2^62, w < q.
#[target_feature(enable = "avx512f,avx512dq")]
pub unsafe fn sub_mul_const_limb(a: &[u64], o: &mut [u64], w: u64, ws: u64, q: u64) {
    assert!(a.len() == o.len() && o.len().is_multiple_of(8) && q < 1 << 62 && w < q);
    let (wv, wsv, qv) = (
        _mm512_set1_epi64(w as i64),
        _mm512_set1_epi64(ws as i64),
        _mm512_set1_epi64(q as i64),
    );
    for c in (0..o.len()).step_by(8) {
        let av = _mm512_loadu_epi64(a.as_ptr().add(c) as *const i64);
        let ov = _mm512_loadu_epi64(o.as_ptr().add(c) as *const i64);
        // a - o + q in [1, 2q): the same residue as sub(a, o).
        let d = _mm512_sub_epi64(_mm512_add_epi64(av, qv), ov);
        let r = sub_if_ge(mul_shoup_lazy(d, wv, wsv, qv), qv);
        _mm512_storeu_epi64(o.as_mut_ptr().add(c) as *mut i64, r);
    }
}

/// out[c] = src[c] mod q for signed 64-bit src, as `Modulus::reduce_i64` (one-word Barrett of |x| with
/// `Modulus::reduce_const`, negated for negative x): the encoder's and `from_signed`'s reduction.
///
/// # Safety
/// As `pointwise_raw`; `src` and `out` of one length, a multiple of 8; q < 2^62.
#[target_feature(enable = "avx512f,avx512dq")]
pub unsafe fn reduce_signed(src: &[i64], out: &mut [u64], q: u64, q_reduce: u64) {
    assert!(src.len() == out.len() && out.len().is_multiple_of(8) && q < 1 << 62);
    let (qv, rv) = (
        _mm512_set1_epi64(q as i64),
        _mm512_set1_epi64(q_reduce as i64),
    );
    let zero = _mm512_setzero_si512();
    if q >= 1 << 30 {
        // The quotient from f64 (no 64-bit high product, which AVX-512 emulates with four 32-bit
        // multiplies): |x| <= 2^63 and q >= 2^30 make the true quotient below 2^33, and |x|, 1/q and
        // their product each carry a relative error below 2^-53 (q itself converts with one more), so
        // the estimate is off by under 2^33 * 2^-51 = 2^-18 before truncation: the truncated quotient is
        // the true one or one off either way, and r = |x| - quot q lies in [-q, 2q) (|r| < 2^63: exact as
        // a signed word). One correction each way leaves the residue, the same as the Barrett path's.
        let inv = _mm512_set1_pd(1.0 / q as f64);
        for c in (0..out.len()).step_by(8) {
            let x = _mm512_loadu_epi64(src.as_ptr().add(c));
            let negative = _mm512_cmplt_epi64_mask(x, zero);
            let magnitude = _mm512_abs_epi64(x);
            let quot = _mm512_cvttpd_epu64(_mm512_mul_pd(_mm512_cvtepu64_pd(magnitude), inv));
            let r = _mm512_sub_epi64(magnitude, _mm512_mullo_epi64(quot, qv));
            let r = _mm512_mask_add_epi64(r, _mm512_cmplt_epi64_mask(r, zero), r, qv);
            let r = sub_if_ge(r, qv);
            let negated = sub_if_ge(_mm512_sub_epi64(qv, r), qv);
            _mm512_storeu_epi64(
                out.as_mut_ptr().add(c) as *mut i64,
                _mm512_mask_mov_epi64(r, negative, negated),
            );
        }
        return;
    }
    for c in (0..out.len()).step_by(8) {
        let x = _mm512_loadu_epi64(src.as_ptr().add(c));
        let negative = _mm512_cmplt_epi64_mask(x, zero);
        // |x| as unsigned (i64::MIN maps to 2^63, as `unsigned_abs`).
        let magnitude = _mm512_abs_epi64(x);
        let r = reduce_with_sign(magnitude, negative, qv, rv);
        _mm512_storeu_epi64(out.as_mut_ptr().add(c) as *mut i64, r);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refs(v: &[Vec<u64>]) -> Vec<&[u64]> {
        v.iter().map(Vec::as_slice).collect()
    }

    /// The split key inner product at the edge of its bound: the largest NTT-friendly primes below 2^60,
    /// `SPLIT_TERMS` terms (7 digits and the lifted pair), residues p - 1 in most words (the largest sum
    /// T = 8 (p - 1)^2 that `fold_split`'s REDC must take) and random ones elsewhere, with and without a
    /// permutation, against u128 arithmetic.
    #[test]
    fn split_inner_product_is_exact_at_its_bound() {
        if !available() {
            return;
        }
        let n = 64;
        let primes = crate::ring::primes::ntt_primes(60, n, 3, &[]).unwrap();
        let mut s = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for p in primes {
            let digits = SPLIT_TERMS - 1;
            let mut draw = |_| -> Vec<u64> {
                (0..n)
                    .map(|c| if c % 4 == 3 { next() % p } else { p - 1 })
                    .collect()
            };
            let xs: Vec<Vec<u64>> = (0..digits).map(&mut draw).collect();
            let bs: Vec<Vec<u64>> = (0..digits).map(&mut draw).collect();
            let as_: Vec<Vec<u64>> = (0..digits).map(&mut draw).collect();
            let (t0, t1) = (draw(0), draw(1));
            let w = p - 1;
            let perm: Vec<u32> = (0..n as u32).map(|c| (c * 5 + 3) % n as u32).collect();
            for permuted in [false, true] {
                let (mut o0, mut o1) = (vec![0u64; n], vec![0u64; n]);
                // SAFETY: the CPU has AVX-512 F + DQ (checked above); lengths, bounds and terms as the
                // kernel asserts.
                unsafe {
                    inner_product_split_limb(
                        &refs(&xs),
                        &refs(&bs),
                        &refs(&as_),
                        permuted.then_some(perm.as_slice()),
                        Some((&t0, &t1, w)),
                        &SplitFold::new(p),
                        &mut o0,
                        &mut o1,
                    )
                };
                for c in 0..n {
                    let src = if permuted { perm[c] as usize } else { c };
                    let sum = |key: &[Vec<u64>], t: &[u64]| -> u64 {
                        let acc = (0..digits)
                            .fold(0u128, |acc, d| acc + xs[d][src] as u128 * key[d][c] as u128)
                            + t[c] as u128 * w as u128;
                        (acc % p as u128) as u64
                    };
                    assert_eq!(o0[c], sum(&bs, &t0), "p {p}, word {c}, permuted {permuted}");
                    assert_eq!(
                        o1[c],
                        sum(&as_, &t1),
                        "p {p}, word {c}, permuted {permuted}"
                    );
                }
            }
        }
    }
}
