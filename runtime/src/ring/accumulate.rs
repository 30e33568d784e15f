//! Multiply-accumulate of degree-1 ciphertext limbs by plaintext limbs: sum_t pt_t (c0_t, c1_t), summed in
//! u128 (or on the IFMA / AVX-512 split kernels) with one reduction per coefficient. Serves the
//! bootstrap's linear transforms and the evaluator's hoisted linear combinations, over Q_l or Q_l P.

use rayon::prelude::*;

use crate::ring::{RingContext, RnsPoly};

/// (o0, o1) = sum_t pts_t (c0_t, c1_t) over every limb of the outputs (q_0..q_(q_len - 1), then P if the
/// operands have it), limb-parallel.
#[expect(
    clippy::too_many_arguments,
    reason = "the operands of one degree-1 multiply-accumulate"
)]
pub fn accumulate_pair(
    ring: &RingContext,
    pts: &[&RnsPoly],
    c0: &[&RnsPoly],
    c1: &[&RnsPoly],
    q_len: usize,
    o0: &mut RnsPoly,
    o1: &mut RnsPoly,
    simd: bool,
) {
    let n = ring.n();
    o0.data_mut()
        .par_chunks_mut(n)
        .zip(o1.data_mut().par_chunks_mut(n))
        .enumerate()
        .for_each(|(limb, (o0, o1))| {
            let p: Vec<&[u64]> = pts.iter().map(|x| x.limb(limb)).collect();
            let x0: Vec<&[u64]> = c0.iter().map(|x| x.limb(limb)).collect();
            let x1: Vec<&[u64]> = c1.iter().map(|x| x.limb(limb)).collect();
            accumulate_limb(ring.modulus(q_len, limb), &p, &x0, &x1, o0, o1, simd);
        });
}

/// `accumulate_pair` with the work split over coefficient blocks of every limb, not
/// over limbs alone: at the low levels where most of the plan's products are (levels 2 and 8: 3 and 9
/// limbs) a split by limbs leaves one of two cores idle for a third of the time at level 2. The
/// kernels are per coefficient, so the result is the same.
pub fn accumulate_pair_blocks(
    ring: &RingContext,
    pts: &[&RnsPoly],
    c0: &[&RnsPoly],
    c1: &[&RnsPoly],
    q_len: usize,
    o0: &mut RnsPoly,
    o1: &mut RnsPoly,
) {
    let n = ring.n();
    // At least 8 tasks per thread, blocks of at least 256 coefficients (a power of two dividing n;
    // the SIMD kernels take multiples of 8).
    let tasks = 8 * rayon::current_num_threads();
    let per_limb = tasks.div_ceil(q_len.max(1)).next_power_of_two();
    let block = (n / per_limb).max(256).min(n);
    o0.data_mut()
        .par_chunks_mut(block)
        .zip(o1.data_mut().par_chunks_mut(block))
        .enumerate()
        .for_each(|(k, (b0, b1))| {
            let (limb, start) = ((k * block) / n, (k * block) % n);
            let range = start..start + b0.len();
            let p: Vec<&[u64]> = pts.iter().map(|x| &x.limb(limb)[range.clone()]).collect();
            let x0: Vec<&[u64]> = c0.iter().map(|x| &x.limb(limb)[range.clone()]).collect();
            let x1: Vec<&[u64]> = c1.iter().map(|x| &x.limb(limb)[range.clone()]).collect();
            accumulate_limb(ring.modulus(q_len, limb), &p, &x0, &x1, b0, b1, true);
        });
}

/// One limb of a degree-1 multiply-accumulate: o0 = sum_t pts_t c0_t, o1 = sum_t pts_t c1_t mod m, on the
/// IFMA kernel when `simd`, the CPU has it and the prime allows it, else in u128.
pub fn accumulate_limb(
    m: &crate::ring::Modulus,
    pts: &[&[u64]],
    c0: &[&[u64]],
    c1: &[&[u64]],
    o0: &mut [u64],
    o1: &mut [u64],
    simd: bool,
) {
    if simd && simd_accumulate_limb(m.value(), pts, c0, c1, o0, o1) {
        return;
    }
    accumulate_limb_u128(m, pts, c0, o0);
    accumulate_limb_u128(m, pts, c1, o1);
}

/// o = sum_t pts_t xs_t mod m in u128, one reduction per `CHUNK` products, block by block of
/// coefficients (the accumulators live on the stack: a fresh N-word u128 buffer per limb and call was
/// 1 MiB of allocation and zeroing each time at N = 2^16).
pub fn accumulate_limb_u128(
    m: &crate::ring::Modulus,
    pts: &[&[u64]],
    xs: &[&[u64]],
    o: &mut [u64],
) {
    // Residues are below q < 2^61, so each product is below 2^122: 32 of them plus a reduced carry fit in
    // a u128.
    const CHUNK: usize = 32;
    const BLOCK: usize = 256;
    let mut acc = [0u128; BLOCK];
    for (b, ob) in o.chunks_mut(BLOCK).enumerate() {
        let start = b * BLOCK;
        let acc = &mut acc[..ob.len()];
        acc.fill(0);
        for (pc, xc) in pts.chunks(CHUNK).zip(xs.chunks(CHUNK)) {
            for (ps, xs) in pc.iter().zip(xc) {
                let (ps, xs) = (&ps[start..start + ob.len()], &xs[start..start + ob.len()]);
                for ((a, &xv), &pv) in acc.iter_mut().zip(xs).zip(ps) {
                    *a += xv as u128 * pv as u128;
                }
            }
            for a in acc.iter_mut() {
                *a = m.reduce_u128(*a) as u128;
            }
        }
        for (o, &a) in ob.iter_mut().zip(acc.iter()) {
            *o = a as u64;
        }
    }
}

/// `accumulate_limb` on the IFMA inner-product kernel (primes below 2^51) or the 64-bit AVX-512 one
/// (30-bit split products, primes below 2^60 and at most `avx512::SPLIT_TERMS` terms: CoeffsToSlots'
/// 60-bit limbs, which took the u128 loop until session 6); false (nothing written) when the CPU, the
/// prime or the term count fits neither, or the length is not a multiple of 8. Both kernels reduce
/// fully, so they give the u128 loop's residues.
#[cfg(target_arch = "x86_64")]
#[expect(
    unsafe_code,
    reason = "calls the IFMA and AVX-512 kernels after checking the CPU, the prime and the lengths"
)]
fn simd_accumulate_limb(
    p: u64,
    pts: &[&[u64]],
    c0: &[&[u64]],
    c1: &[&[u64]],
    o0: &mut [u64],
    o1: &mut [u64],
) -> bool {
    use crate::ring::{avx512, ifma};
    let n = o0.len();
    let lengths_agree = o1.len() == n
        && [pts, c0, c1]
            .iter()
            .all(|v| v.len() == pts.len() && v.iter().all(|l| l.len() == n));
    if !n.is_multiple_of(8) || !lengths_agree {
        return false;
    }
    if ifma::inner_product_fits(pts.len(), p) && ifma::available() {
        // SAFETY: the CPU has IFMA and the sum fits (checked above); all limbs have n residues below p
        // (reduced NTT-form polynomials at one level); the kernel asserts the lengths again.
        unsafe { ifma::inner_product_limb(pts, c0, c1, None, &ifma::FoldConsts::new(p), o0, o1) };
        return true;
    }
    if pts.len() <= avx512::SPLIT_TERMS && avx512::split_fits(p) && avx512::available() {
        // SAFETY: the CPU has AVX-512 F + DQ, the prime is below 2^60 and the terms fit (checked
        // above); residues as above; the kernel asserts the lengths again.
        unsafe {
            avx512::inner_product_split_limb(
                pts,
                c0,
                c1,
                None,
                None,
                &avx512::SplitFold::new(p),
                o0,
                o1,
            )
        };
        return true;
    }
    false
}

#[cfg(not(target_arch = "x86_64"))]
fn simd_accumulate_limb(
    _: u64,
    _: &[&[u64]],
    _: &[&[u64]],
    _: &[&[u64]],
    _: &mut [u64],
    _: &mut [u64],
) -> bool {
    false
}
