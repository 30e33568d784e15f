//! Limb-wise kernels of the key switch and the rescale, on the AVX-512 IFMA path where the CPU and the
//! prime allow it (`ring/ifma.rs`) and on a scalar path otherwise. Both paths give the same residues.

use crate::ring::modulus::{Modulus, ShoupConst};

/// Whether the IFMA kernels serve a limb of `len` words under `m`.
#[cfg(target_arch = "x86_64")]
fn ifma_serves(m: &Modulus, len: usize) -> bool {
    len.is_multiple_of(8) && m.value() < 1 << 51 && crate::ring::ifma::available()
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
        #![proptest_config(ProptestConfig::with_cases(48))]
        /// The IFMA and scalar paths agree exactly (and the scalar path matches u128 arithmetic), for
        /// 30-50-bit primes, residues up to p - 1 and lengths with and without a multiple of 8.
        #[test]
        fn simd_and_scalar_limb_kernels_agree(
            seed in any::<u64>(),
            bits in prop::sample::select(vec![30u32, 40, 50]),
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
                // Hit the edges (0 and p - 1) as well as random residues.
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
