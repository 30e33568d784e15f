//! Limb-wise kernels of the key switch and the rescale, on the AVX-512 IFMA path where the CPU and the
//! prime allow it (`ring/ifma.rs`) and on a scalar path otherwise. Both paths give the same residues.

use crate::ring::modulus::{Modulus, ShoupConst};

/// Whether the IFMA kernels serve a limb of `len` words under `m`.
#[cfg(target_arch = "x86_64")]
fn ifma_serves(m: &Modulus, len: usize) -> bool {
    len.is_multiple_of(8) && m.value() < 1 << 51 && crate::ring::ifma::available()
}

/// The element-wise operations of `pointwise`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pointwise {
    Add,
    Sub,
    /// a * b mod m (`Modulus::mul`).
    Mul,
}

/// Whether the AVX-512 (F + DQ) kernels of `ring/avx512.rs` serve a limb of `len` words under `m`.
#[cfg(target_arch = "x86_64")]
fn avx512_serves(m: &Modulus, len: usize) -> bool {
    len.is_multiple_of(8) && m.value() < 1 << 62 && crate::ring::avx512::available()
}

#[inline(always)]
fn scalar_op(m: &Modulus, op: Pointwise, a: u64, b: u64) -> u64 {
    match op {
        Pointwise::Add => m.add(a, b),
        Pointwise::Sub => m.sub(a, b),
        Pointwise::Mul => m.mul(a, b),
    }
}

/// out = a op b mod m, element-wise (every residue below m).
pub fn pointwise(m: &Modulus, op: Pointwise, a: &[u64], b: &[u64], out: &mut [u64]) {
    pointwise_with(m, op, a, b, out, true);
}

/// `pointwise`, on the scalar path unless `simd` (for the paired tests).
pub fn pointwise_with(
    m: &Modulus,
    op: Pointwise,
    a: &[u64],
    b: &[u64],
    out: &mut [u64],
    simd: bool,
) {
    assert!(a.len() == out.len() && b.len() == out.len());
    #[cfg(target_arch = "x86_64")]
    if simd && avx512_serves(m, out.len()) {
        let (bits, mu) = m.barrett_consts();
        // SAFETY: the CPU has the features and the prime is below 2^62 (checked above); the three slices
        // have the same length, a multiple of 8 (asserted and checked).
        #[expect(unsafe_code, reason = "AVX-512 kernel after the run-time CPU check")]
        unsafe {
            crate::ring::avx512::pointwise_raw(
                op,
                a.as_ptr(),
                b.as_ptr(),
                out.as_mut_ptr(),
                out.len(),
                m.value(),
                bits,
                mu,
            )
        };
        return;
    }
    let _ = simd;
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = scalar_op(m, op, x, y);
    }
}

/// x = x op b mod m, element-wise, in place.
pub fn pointwise_assign(m: &Modulus, op: Pointwise, x: &mut [u64], b: &[u64]) {
    pointwise_assign_with(m, op, x, b, true);
}

/// `pointwise_assign`, on the scalar path unless `simd`.
pub fn pointwise_assign_with(m: &Modulus, op: Pointwise, x: &mut [u64], b: &[u64], simd: bool) {
    assert_eq!(x.len(), b.len());
    #[cfg(target_arch = "x86_64")]
    if simd && avx512_serves(m, x.len()) {
        let (bits, mu) = m.barrett_consts();
        let p = x.as_mut_ptr();
        // SAFETY: as in `pointwise_with`; the kernel reads each word of x before it writes it.
        #[expect(unsafe_code, reason = "AVX-512 kernel after the run-time CPU check")]
        unsafe {
            crate::ring::avx512::pointwise_raw(op, p, b.as_ptr(), p, x.len(), m.value(), bits, mu)
        };
        return;
    }
    let _ = simd;
    for (x, &y) in x.iter_mut().zip(b) {
        *x = scalar_op(m, op, *x, y);
    }
}

/// x = -x mod m, in place.
pub fn neg_assign(m: &Modulus, x: &mut [u64]) {
    neg_assign_with(m, x, true);
}

/// `neg_assign`, on the scalar path unless `simd`.
pub fn neg_assign_with(m: &Modulus, x: &mut [u64], simd: bool) {
    #[cfg(target_arch = "x86_64")]
    if simd && avx512_serves(m, x.len()) {
        let p = x.as_mut_ptr();
        // SAFETY: as in `pointwise_assign_with`.
        #[expect(unsafe_code, reason = "AVX-512 kernel after the run-time CPU check")]
        unsafe {
            crate::ring::avx512::neg_raw(p, p, x.len(), m.value())
        };
        return;
    }
    let _ = simd;
    x.iter_mut().for_each(|v| *v = m.neg(*v));
}

/// out = a * w mod m for a constant w (Shoup), every a below 2^64.
pub fn mul_const(m: &Modulus, a: &[u64], w: ShoupConst, out: &mut [u64]) {
    mul_const_with(m, a, w, out, true);
}

/// `mul_const`, on the scalar path unless `simd`.
pub fn mul_const_with(m: &Modulus, a: &[u64], w: ShoupConst, out: &mut [u64], simd: bool) {
    assert_eq!(a.len(), out.len());
    #[cfg(target_arch = "x86_64")]
    if simd && avx512_serves(m, out.len()) {
        // SAFETY: as in `pointwise_with`; w < m (a `ShoupConst`).
        #[expect(unsafe_code, reason = "AVX-512 kernel after the run-time CPU check")]
        unsafe {
            crate::ring::avx512::mul_shoup_raw(
                a.as_ptr(),
                out.as_mut_ptr(),
                out.len(),
                w.w,
                w.shoup,
                m.value(),
            )
        };
        return;
    }
    let _ = simd;
    for (o, &x) in out.iter_mut().zip(a) {
        *o = m.mul_shoup(x, w.w, w.shoup);
    }
}

/// x = x * w mod m in place for a constant w (Shoup).
pub fn mul_const_assign(m: &Modulus, x: &mut [u64], w: ShoupConst) {
    #[cfg(target_arch = "x86_64")]
    if avx512_serves(m, x.len()) {
        let p = x.as_mut_ptr();
        // SAFETY: as in `mul_const_with`; the kernel reads each word before it writes it.
        #[expect(unsafe_code, reason = "AVX-512 kernel after the run-time CPU check")]
        unsafe {
            crate::ring::avx512::mul_shoup_raw(p, p, x.len(), w.w, w.shoup, m.value())
        };
        return;
    }
    for v in x.iter_mut() {
        *v = m.mul_shoup(*v, w.w, w.shoup);
    }
}

/// out = [centre_l(src)]_m: residues of the modulus `l` taken to (-l/2, l/2] and reduced mod m (the
/// rescale's and ModDown's lift of the dropped limb to the other primes).
pub fn reduce_centred(m: &Modulus, l: &Modulus, src: &[u64], out: &mut [u64]) {
    reduce_centred_with(m, l, src, out, true);
}

/// `reduce_centred`, on the scalar path unless `simd`.
pub fn reduce_centred_with(m: &Modulus, l: &Modulus, src: &[u64], out: &mut [u64], simd: bool) {
    assert_eq!(src.len(), out.len());
    #[cfg(target_arch = "x86_64")]
    if simd && avx512_serves(m, out.len()) && l.value() < 1 << 62 {
        // SAFETY: as in `pointwise_with`.
        #[expect(unsafe_code, reason = "AVX-512 kernel after the run-time CPU check")]
        unsafe {
            crate::ring::avx512::reduce_centred(src, out, l.value(), m.value(), m.reduce_const())
        };
        return;
    }
    let _ = simd;
    for (o, &v) in out.iter_mut().zip(src) {
        *o = m.reduce_i64(l.center(v));
    }
}

/// One limb of the tensor product of (x0, x1) and (y0, y1), x = [x0, x1, y0, y1]: o0 = x0 y0,
/// o1 = x0 y1 + x1 y0, o2 = x1 y1 mod m.
pub fn tensor(m: &Modulus, x: [&[u64]; 4], o: [&mut [u64]; 3]) {
    tensor_with(m, x, o, true);
}

/// `tensor`, on the scalar path unless `simd`: IFMA below 2^51, the 64-bit AVX-512 kernel above.
pub fn tensor_with(m: &Modulus, x: [&[u64]; 4], o: [&mut [u64]; 3], simd: bool) {
    let n = o[0].len();
    assert!(x.iter().all(|s| s.len() == n) && o.iter().all(|s| s.len() == n));
    let [x0, x1, y0, y1] = x;
    #[cfg(target_arch = "x86_64")]
    if simd && n.is_multiple_of(8) {
        use crate::ring::ifma;
        let [o0, o1, o2] = o;
        if ifma::inner_product_fits(2, m.value()) && ifma::available() {
            // SAFETY: the CPU has IFMA and the bound holds (checked above); the kernel asserts lengths.
            #[expect(unsafe_code, reason = "IFMA kernel after the run-time CPU check")]
            unsafe {
                ifma::tensor_limb(
                    x0,
                    x1,
                    y0,
                    y1,
                    &ifma::FoldConsts::new(m.value()),
                    o0,
                    o1,
                    o2,
                )
            };
            return;
        }
        if avx512_serves(m, n) {
            let (bits, mu) = m.barrett_consts();
            // SAFETY: the CPU has AVX-512 F + DQ and the prime is below 2^62 (checked above).
            #[expect(unsafe_code, reason = "AVX-512 kernel after the run-time CPU check")]
            unsafe {
                crate::ring::avx512::tensor_limb(x0, x1, y0, y1, m.value(), bits, mu, [o0, o1, o2])
            };
            return;
        }
        tensor_scalar(m, x, [o0, o1, o2]);
        return;
    }
    let _ = simd;
    tensor_scalar(m, x, o);
}

fn tensor_scalar(m: &Modulus, x: [&[u64]; 4], o: [&mut [u64]; 3]) {
    let [x0, x1, y0, y1] = x;
    let [o0, o1, o2] = o;
    for c in 0..o0.len() {
        o0[c] = m.mul(x0[c], y0[c]);
        o1[c] = m.reduce_u128(x0[c] as u128 * y1[c] as u128 + x1[c] as u128 * y0[c] as u128);
        o2[c] = m.mul(x1[c], y1[c]);
    }
}

/// out = src mod m for small signed integers (the same integers in every limb: encodings, `from_signed`).
pub fn reduce_signed(m: &Modulus, src: &[i64], out: &mut [u64]) {
    reduce_signed_with(m, src, out, true);
}

/// `reduce_signed`, on the scalar path unless `simd`.
pub fn reduce_signed_with(m: &Modulus, src: &[i64], out: &mut [u64], simd: bool) {
    assert_eq!(src.len(), out.len());
    #[cfg(target_arch = "x86_64")]
    if simd && avx512_serves(m, out.len()) {
        // SAFETY: as in `pointwise_with`.
        #[expect(unsafe_code, reason = "AVX-512 kernel after the run-time CPU check")]
        unsafe {
            crate::ring::avx512::reduce_signed(src, out, m.value(), m.reduce_const())
        };
        return;
    }
    let _ = simd;
    for (o, &c) in out.iter_mut().zip(src) {
        *o = m.reduce_i64(c);
    }
}

/// o = (a - o) * w mod m, in place over `o` (every residue below m).
pub fn sub_mul_const(m: &Modulus, a: &[u64], o: &mut [u64], w: ShoupConst) {
    sub_mul_const_with(m, a, o, w, true);
}

/// `sub_mul_const`, on the scalar path unless `simd` (for the paired tests).
pub fn sub_mul_const_with(m: &Modulus, a: &[u64], o: &mut [u64], w: ShoupConst, simd: bool) {
    debug_assert_eq!(a.len(), o.len());
    #[cfg(target_arch = "x86_64")]
    if simd && ifma_serves(m, o.len()) {
        let ws = crate::ring::ifma::shoup52(w.w, m.value());
        // SAFETY: the CPU has IFMA and the prime is below 2^51 (checked above); the kernel asserts the
        // lengths.
        #[expect(unsafe_code, reason = "IFMA kernel after the run-time CPU check")]
        unsafe {
            crate::ring::ifma::sub_mul_const_limb(a, o, w.w, ws, m.value())
        };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if simd && avx512_serves(m, o.len()) {
        // SAFETY: the CPU has AVX-512 F + DQ and the prime is below 2^62 (checked above); the kernel
        // asserts the lengths.
        #[expect(unsafe_code, reason = "AVX-512 kernel after the run-time CPU check")]
        unsafe {
            crate::ring::avx512::sub_mul_const_limb(a, o, w.w, w.shoup, m.value())
        };
        return;
    }
    let _ = simd;
    for (c, &x) in o.iter_mut().zip(a) {
        *c = m.mul_shoup(m.sub(x, *c), w.w, w.shoup);
    }
}

/// x = x + y * w mod m, in place over `x` (every residue below m).
pub fn mul_add_const(m: &Modulus, x: &mut [u64], y: &[u64], w: ShoupConst) {
    mul_add_const_with(m, x, y, w, true);
}

/// `mul_add_const`, on the scalar path unless `simd` (for the paired tests).
pub fn mul_add_const_with(m: &Modulus, x: &mut [u64], y: &[u64], w: ShoupConst, simd: bool) {
    debug_assert_eq!(x.len(), y.len());
    #[cfg(target_arch = "x86_64")]
    if simd && ifma_serves(m, x.len()) {
        let ws = crate::ring::ifma::shoup52(w.w, m.value());
        // SAFETY: as in `sub_mul_const_with`.
        #[expect(unsafe_code, reason = "IFMA kernel after the run-time CPU check")]
        unsafe {
            crate::ring::ifma::mul_add_const_limb(x, y, w.w, ws, m.value())
        };
        return;
    }
    let _ = simd;
    for (a, &b) in x.iter_mut().zip(y) {
        *a = m.add(*a, m.mul_shoup(b, w.w, w.shoup));
    }
}

/// out[c] = src[perm[c]]: an automorphism in NTT form (`automorphism::ntt_permutation`).
pub fn permute(src: &[u64], perm: &[u32], out: &mut [u64]) {
    permute_with(src, perm, out, true);
}

/// `permute`, on the scalar path unless `simd`.
pub fn permute_with(src: &[u64], perm: &[u32], out: &mut [u64], simd: bool) {
    debug_assert_eq!(perm.len(), out.len());
    #[cfg(target_arch = "x86_64")]
    if simd && out.len().is_multiple_of(8) && crate::ring::ifma::available() {
        // SAFETY: the CPU has the features (checked above); the kernel asserts lengths and indices.
        #[expect(unsafe_code, reason = "AVX-512 gather after the run-time CPU check")]
        unsafe {
            crate::ring::ifma::permute_limb(src, perm, out)
        };
        return;
    }
    let _ = simd;
    crate::ring::automorphism::permute_ntt(src, perm, out);
}

/// o[c] = o[c] + src[perm[c]] mod m: adds the automorphic image of `src` (NTT form).
pub fn permute_add(m: &Modulus, src: &[u64], perm: &[u32], o: &mut [u64]) {
    permute_add_with(m, src, perm, o, true);
}

/// `permute_add`, on the scalar path unless `simd`.
pub fn permute_add_with(m: &Modulus, src: &[u64], perm: &[u32], o: &mut [u64], simd: bool) {
    debug_assert_eq!(perm.len(), o.len());
    #[cfg(target_arch = "x86_64")]
    if simd && o.len().is_multiple_of(8) && crate::ring::ifma::available() {
        // SAFETY: as in `permute_with`; every modulus of the ring is below 2^62.
        #[expect(unsafe_code, reason = "AVX-512 gather after the run-time CPU check")]
        unsafe {
            crate::ring::ifma::permute_add_limb(src, perm, o, m.value())
        };
        return;
    }
    let _ = simd;
    for (x, &i) in o.iter_mut().zip(perm) {
        *x = m.add(*x, src[i as usize]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ring::primes::ntt_primes;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// The AVX-512 element-wise kernels equal the scalar `Modulus` arithmetic bit for bit, for 30- to
        /// 61-bit primes (the 60-bit ones are the bootstrap's), lengths with and without a multiple of 8,
        /// edge residues (0, p - 1) and random ones; the scalar path equals u128 arithmetic.
        #[test]
        fn avx512_and_scalar_pointwise_kernels_agree(
            seed in any::<u64>(),
            bits in prop::sample::select(vec![30u32, 40, 50, 52, 55, 60, 61]),
            len in prop::sample::select(vec![8usize, 64, 1024, 13]),
            w_raw in any::<u64>(),
        ) {
            let p = ntt_primes(bits, 1024, 1, &[]).unwrap()[0];
            let m = Modulus::new(p);
            let w = ShoupConst::new(&m, w_raw);
            let mut s = seed | 1;
            let mut next = || {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                match s % 8 { 0 => 0, 1 => p - 1, _ => s % p }
            };
            let a: Vec<u64> = (0..len).map(|_| next()).collect();
            let b: Vec<u64> = (0..len).map(|_| next()).collect();
            let wide = |x: u128| (x % p as u128) as u64;
            for op in [Pointwise::Add, Pointwise::Sub, Pointwise::Mul] {
                let (mut o_simd, mut o_scalar) = (vec![0u64; len], vec![0u64; len]);
                pointwise_with(&m, op, &a, &b, &mut o_simd, true);
                pointwise_with(&m, op, &a, &b, &mut o_scalar, false);
                prop_assert_eq!(&o_simd, &o_scalar);
                let mut in_place = a.clone();
                pointwise_assign_with(&m, op, &mut in_place, &b, true);
                prop_assert_eq!(&in_place, &o_scalar);
                for c in 0..len {
                    let (x, y) = (a[c] as u128, b[c] as u128);
                    let want = match op {
                        Pointwise::Add => wide(x + y),
                        Pointwise::Sub => wide(x + p as u128 - y),
                        Pointwise::Mul => wide(x * y),
                    };
                    prop_assert_eq!(o_scalar[c], want);
                }
            }
            // The tensor product of (a, b) with (b, a reversed).
            let r: Vec<u64> = a.iter().rev().copied().collect();
            let mut t_simd = vec![vec![0u64; len]; 3];
            let mut t_scalar = vec![vec![0u64; len]; 3];
            {
                let [o0, o1, o2] = &mut t_simd[..] else { unreachable!() };
                tensor_with(&m, [&a, &b, &b, &r], [o0, o1, o2], true);
                let [o0, o1, o2] = &mut t_scalar[..] else { unreachable!() };
                tensor_with(&m, [&a, &b, &b, &r], [o0, o1, o2], false);
            }
            prop_assert_eq!(&t_simd, &t_scalar);
            for c in 0..len {
                let (x0, x1, y0, y1) = (a[c] as u128, b[c] as u128, b[c] as u128, r[c] as u128);
                prop_assert_eq!(t_scalar[0][c], wide(x0 * y0));
                prop_assert_eq!(t_scalar[1][c], wide(x0 * y1 + x1 * y0));
                prop_assert_eq!(t_scalar[2][c], wide(x1 * y1));
            }
            // Centred lift from another prime (30 to 61 bits) to this one.
            let l = Modulus::new(ntt_primes(30 + (w_raw % 32) as u32, 1024, 1, &[]).unwrap()[0]);
            let from_l: Vec<u64> = a.iter().map(|&x| x % l.value()).collect();
            let (mut r_simd, mut r_scalar) = (vec![0u64; len], vec![0u64; len]);
            reduce_centred_with(&m, &l, &from_l, &mut r_simd, true);
            reduce_centred_with(&m, &l, &from_l, &mut r_scalar, false);
            prop_assert_eq!(&r_simd, &r_scalar);
            for c in 0..len {
                let centred = l.center(from_l[c]) as i128;
                prop_assert_eq!(r_scalar[c] as i128, centred.rem_euclid(p as i128));
            }
            // Signed integers of every size, i64::MIN and MAX included.
            let signed: Vec<i64> = a
                .iter()
                .enumerate()
                .map(|(c, &x)| {
                    let x = x.wrapping_mul(0x9E37_79B9_7F4A_7C15) as i64;
                    match c % 5 { 0 => i64::MIN, 1 => i64::MAX, 2 => x >> 40, _ => x }
                })
                .collect();
            let (mut i_simd, mut i_scalar) = (vec![0u64; len], vec![0u64; len]);
            reduce_signed_with(&m, &signed, &mut i_simd, true);
            reduce_signed_with(&m, &signed, &mut i_scalar, false);
            prop_assert_eq!(&i_simd, &i_scalar);
            for c in 0..len {
                prop_assert_eq!(i_scalar[c] as i128, (signed[c] as i128).rem_euclid(p as i128));
            }
            let (mut n_simd, mut n_scalar) = (a.clone(), a.clone());
            neg_assign_with(&m, &mut n_simd, true);
            neg_assign_with(&m, &mut n_scalar, false);
            prop_assert_eq!(&n_simd, &n_scalar);
            // Shoup products accept any 64-bit input.
            let raw: Vec<u64> = (0..len).map(|c| a[c].wrapping_mul(0x9E37_79B9_7F4A_7C15)).collect();
            let (mut c_simd, mut c_scalar) = (vec![0u64; len], vec![0u64; len]);
            mul_const_with(&m, &raw, w, &mut c_simd, true);
            mul_const_with(&m, &raw, w, &mut c_scalar, false);
            prop_assert_eq!(&c_simd, &c_scalar);
            let mut c_in_place = raw.clone();
            mul_const_assign(&m, &mut c_in_place, w);
            prop_assert_eq!(&c_in_place, &c_scalar);
            for c in 0..len {
                prop_assert_eq!(c_scalar[c], wide(raw[c] as u128 * w.w as u128));
                prop_assert_eq!(n_scalar[c], wide(p as u128 - a[c] as u128));
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        /// The IFMA and scalar paths agree exactly (and the scalar path matches u128 arithmetic), for
        /// 30-50-bit primes, residues up to p - 1 and lengths with and without a multiple of 8.
        #[test]
        fn simd_and_scalar_limb_kernels_agree(
            seed in any::<u64>(),
            bits in prop::sample::select(vec![30u32, 40, 50, 60]),
            len in prop::sample::select(vec![8usize, 64, 1024, 13]),
            w_raw in any::<u64>(),
        ) {
            let p = ntt_primes(bits, 1024, 1, &[]).unwrap()[0];
            let m = Modulus::new(p);
            let w = ShoupConst::new(&m, w_raw);
            let mut s = seed | 1;
            let mut next = || {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                // Hit the edges (0 and p - 1) as well as random residues (60-bit primes: the 64-bit
                // AVX-512 kernel where IFMA does not serve).
                match s % 8 { 0 => 0, 1 => p - 1, _ => s % p }
            };
            let a: Vec<u64> = (0..len).map(|_| next()).collect();
            let b: Vec<u64> = (0..len).map(|_| next()).collect();
            let (mut o_simd, mut o_scalar) = (b.clone(), b.clone());
            sub_mul_const_with(&m, &a, &mut o_simd, w, true);
            sub_mul_const_with(&m, &a, &mut o_scalar, w, false);
            prop_assert_eq!(&o_simd, &o_scalar);
            for c in 0..len {
                let want = ((a[c] as u128 + p as u128 - b[c] as u128) * w.w as u128 % p as u128) as u64;
                prop_assert_eq!(o_scalar[c], want);
            }
            let (mut x_simd, mut x_scalar) = (a.clone(), a.clone());
            mul_add_const_with(&m, &mut x_simd, &b, w, true);
            mul_add_const_with(&m, &mut x_scalar, &b, w, false);
            prop_assert_eq!(&x_simd, &x_scalar);
            for c in 0..len {
                let want = ((a[c] as u128 + b[c] as u128 * w.w as u128) % p as u128) as u64;
                prop_assert_eq!(x_scalar[c], want);
            }
            // A permutation of the indices (reversal composed with a rotation), as an automorphism is.
            let perm: Vec<u32> = (0..len).map(|c| ((len - 1 - c + (w_raw as usize % len)) % len) as u32).collect();
            let (mut p_simd, mut p_scalar) = (vec![0u64; len], vec![0u64; len]);
            permute_with(&a, &perm, &mut p_simd, true);
            permute_with(&a, &perm, &mut p_scalar, false);
            prop_assert_eq!(&p_simd, &p_scalar);
            let (mut s_simd, mut s_scalar) = (b.clone(), b.clone());
            permute_add_with(&m, &a, &perm, &mut s_simd, true);
            permute_add_with(&m, &a, &perm, &mut s_scalar, false);
            prop_assert_eq!(&s_simd, &s_scalar);
            for c in 0..len {
                prop_assert_eq!(p_scalar[c], a[perm[c] as usize]);
                prop_assert_eq!(s_scalar[c], ((a[perm[c] as usize] as u128 + b[c] as u128) % p as u128) as u64);
            }
        }
    }
}
