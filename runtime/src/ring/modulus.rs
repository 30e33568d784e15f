//! Arithmetic modulo one word-sized prime: Barrett reduction of 128-bit values and Shoup multiplication by
//! precomputed constants.

/// A modulus q < 2^62 with its Barrett constant floor(2^128 / q).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Modulus {
    q: u64,
    /// floor(2^128 / q) split into (low, high) words.
    barrett_lo: u64,
    barrett_hi: u64,
    /// k = bit length of q and floor(2^(2k) / q), for the two-multiplication Barrett of products < q^2.
    bits: u32,
    mu: u64,
    /// floor(2^(2k+4) / q), for sums of up to 16 products (`reduce_sum`).
    mu_wide: u64,
}

impl Modulus {
    /// `q` must be odd, greater than 2 and below 2^62 (the callers pass NTT primes).
    pub fn new(q: u64) -> Self {
        debug_assert!(q > 2 && q < (1 << 62));
        // floor(2^128 / q) = floor((2^128 - 1) / q) for q not a power of two.
        let ratio = u128::MAX / q as u128;
        let bits = 64 - q.leading_zeros();
        let mu = ((1u128 << (2 * bits)) / q as u128) as u64;
        let mu_wide = ((1u128 << (2 * bits + 4)) / q as u128) as u64;
        Self {
            q,
            barrett_lo: ratio as u64,
            barrett_hi: (ratio >> 64) as u64,
            bits,
            mu,
            mu_wide,
        }
    }

    #[inline(always)]
    pub fn value(&self) -> u64 {
        self.q
    }

    /// (bits of q, floor(2^(2 bits) / q)): the constants of `mul`'s Barrett reduction, for the vector
    /// kernels that reproduce it (`ring/avx512.rs`).
    #[inline(always)]
    pub fn barrett_consts(&self) -> (u32, u64) {
        (self.bits, self.mu)
    }

    /// x mod q for any 128-bit x (SEAL's barrett_reduce_128).
    #[inline(always)]
    pub fn reduce_u128(&self, x: u128) -> u64 {
        let x_lo = x as u64;
        let x_hi = (x >> 64) as u64;
        // Middle words of x * ratio / 2^128.
        let carry = ((x_lo as u128 * self.barrett_lo as u128) >> 64) as u64;
        let t2 = x_lo as u128 * self.barrett_hi as u128;
        let (mid, c1) = (t2 as u64).overflowing_add(carry);
        let tmp1 = (t2 >> 64) as u64 + c1 as u64;
        let t3 = x_hi as u128 * self.barrett_lo as u128;
        let (_, c2) = mid.overflowing_add(t3 as u64);
        let tmp3 = (t3 >> 64) as u64 + c2 as u64;
        let quot = x_hi
            .wrapping_mul(self.barrett_hi)
            .wrapping_add(tmp1)
            .wrapping_add(tmp3);
        let r = x_lo.wrapping_sub(quot.wrapping_mul(self.q));
        if r >= self.q {
            r - self.q
        } else {
            r
        }
    }

    /// The largest x that `reduce_sum` accepts: 2^(2k+4) - 1 (e.g. 16 products of residues below q).
    #[inline(always)]
    pub fn reduce_sum_bound(&self) -> u128 {
        (1u128 << (2 * self.bits + 4)) - 1
    }

    /// Whether `reduce_sum` is valid for every input up to `max`.
    #[inline(always)]
    pub fn can_reduce_sum(&self, max: u128) -> bool {
        self.bits <= 59 && max <= self.reduce_sum_bound()
    }

    /// x mod q for x < 2^(2k+4), k = bits(q), with two wide multiplications (Barrett with shifts k-1 and
    /// k+5; the quotient estimate is short by at most 3, q < 2^59 keeps every step in range).
    #[inline(always)]
    pub fn reduce_sum(&self, x: u128) -> u64 {
        debug_assert!(x <= self.reduce_sum_bound() && self.bits <= 59);
        let t = (x >> (self.bits - 1)) as u64;
        let quot = ((t as u128 * self.mu_wide as u128) >> (self.bits + 5)) as u64;
        let mut r = (x as u64).wrapping_sub(quot.wrapping_mul(self.q));
        while r >= self.q {
            r -= self.q;
        }
        r
    }

    /// floor(2^128 / q) >> 64: the constant of `reduce`'s one-word Barrett reduction.
    #[inline(always)]
    pub fn reduce_const(&self) -> u64 {
        self.barrett_hi
    }

    /// x mod q for a 64-bit x.
    #[inline(always)]
    pub fn reduce(&self, x: u64) -> u64 {
        // One-word Barrett: quotient estimate from the high ratio word.
        let quot = ((x as u128 * self.barrett_hi as u128) >> 64) as u64;
        let r = x.wrapping_sub(quot.wrapping_mul(self.q));
        if r >= self.q {
            r - self.q
        } else {
            r
        }
    }

    /// A signed integer mod q.
    #[inline(always)]
    pub fn reduce_i64(&self, x: i64) -> u64 {
        let r = self.reduce(x.unsigned_abs());
        if x < 0 {
            self.neg(r)
        } else {
            r
        }
    }

    #[inline(always)]
    pub fn add(&self, a: u64, b: u64) -> u64 {
        let s = a + b;
        if s >= self.q {
            s - self.q
        } else {
            s
        }
    }

    #[inline(always)]
    pub fn sub(&self, a: u64, b: u64) -> u64 {
        if a >= b {
            a - b
        } else {
            a + self.q - b
        }
    }

    #[inline(always)]
    pub fn neg(&self, a: u64) -> u64 {
        if a == 0 {
            0
        } else {
            self.q - a
        }
    }

    /// a * b mod q for a, b < q: Barrett with k = bits(q), two wide multiplications (vs four for a general
    /// 128-bit reduction). The quotient estimate is short by at most 2, hence two corrections.
    #[inline(always)]
    pub fn mul(&self, a: u64, b: u64) -> u64 {
        let x = a as u128 * b as u128;
        let t = (x >> (self.bits - 1)) as u64;
        let quot = ((t as u128 * self.mu as u128) >> (self.bits + 1)) as u64;
        let mut r = (x as u64).wrapping_sub(quot.wrapping_mul(self.q));
        if r >= self.q {
            r -= self.q;
        }
        if r >= self.q {
            r -= self.q;
        }
        r
    }

    /// floor(w * 2^64 / q): the Shoup companion of a constant w < q.
    #[inline]
    pub fn shoup(&self, w: u64) -> u64 {
        (((w as u128) << 64) / self.q as u128) as u64
    }

    /// a * w mod q with w's Shoup companion (a < 2^64, result < q).
    #[inline(always)]
    pub fn mul_shoup(&self, a: u64, w: u64, w_shoup: u64) -> u64 {
        let r = self.mul_shoup_lazy(a, w, w_shoup);
        if r >= self.q {
            r - self.q
        } else {
            r
        }
    }

    /// a * w mod q up to one extra q (result < 2q).
    #[inline(always)]
    pub fn mul_shoup_lazy(&self, a: u64, w: u64, w_shoup: u64) -> u64 {
        let quot = ((a as u128 * w_shoup as u128) >> 64) as u64;
        a.wrapping_mul(w).wrapping_sub(quot.wrapping_mul(self.q))
    }

    pub fn pow(&self, mut base: u64, mut exp: u64) -> u64 {
        let mut acc = 1u64;
        base %= self.q;
        while exp > 0 {
            if exp & 1 == 1 {
                acc = self.mul(acc, base);
            }
            base = self.mul(base, base);
            exp >>= 1;
        }
        acc
    }

    /// Inverse of a nonzero a modulo the prime q (Fermat).
    pub fn inv(&self, a: u64) -> u64 {
        self.pow(a, self.q - 2)
    }

    /// The centred representative of a in (-q/2, q/2].
    #[inline(always)]
    pub fn center(&self, a: u64) -> i64 {
        if a > self.q / 2 {
            a as i64 - self.q as i64
        } else {
            a as i64
        }
    }
}

/// A constant w mod q with its Shoup companion, for repeated multiplications by w.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShoupConst {
    pub w: u64,
    pub shoup: u64,
}

impl ShoupConst {
    pub fn new(m: &Modulus, w: u64) -> Self {
        let w = w % m.value();
        Self {
            w,
            shoup: m.shoup(w),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const PRIMES: [u64; 4] = [
        0x3fff_ffff_ffc0_0001 >> 2,
        1_125_899_906_826_241,
        1_099_511_480_321,
        268_369_921,
    ];

    proptest! {
        #[test]
        fn reduce_u128_matches_naive(x in any::<u128>(), pi in 0usize..4) {
            let m = Modulus::new(PRIMES[pi] | 1);
            prop_assert_eq!(m.reduce_u128(x) as u128, x % (m.value() as u128));
        }

        #[test]
        fn reduce_and_mul_match_naive(a in any::<u64>(), b in any::<u64>(), pi in 0usize..4) {
            let m = Modulus::new(PRIMES[pi] | 1);
            let q = m.value();
            prop_assert_eq!(m.reduce(a), a % q);
            let (a, b) = (a % q, b % q);
            prop_assert_eq!(m.mul(a, b) as u128, (a as u128 * b as u128) % q as u128);
            prop_assert_eq!(m.add(a, b) as u128, (a as u128 + b as u128) % q as u128);
            prop_assert_eq!(m.sub(a, b) as u128, (a as u128 + q as u128 - b as u128) % q as u128);
            let w = ShoupConst::new(&m, b);
            prop_assert_eq!(m.mul_shoup(a, w.w, w.shoup) as u128, (a as u128 * b as u128) % q as u128);
            prop_assert!(m.mul_shoup_lazy(a, w.w, w.shoup) < 2 * q);
        }

        #[test]
        fn reduce_sum_matches_naive(a in any::<u64>(), b in any::<u64>(), terms in 1u128..=16, pi in 1usize..4) {
            let m = Modulus::new(PRIMES[pi] | 1);
            let q = m.value() as u128;
            let x = ((a as u128 % q) * (b as u128 % q)) * terms;
            let x = x.min(m.reduce_sum_bound());
            prop_assert_eq!(m.reduce_sum(x) as u128, x % q);
        }

        #[test]
        fn signed_reduction_and_centering(x in any::<i64>(), pi in 0usize..4) {
            let m = Modulus::new(PRIMES[pi] | 1);
            let q = m.value() as i128;
            let r = m.reduce_i64(x) as i128;
            prop_assert_eq!(r, (x as i128).rem_euclid(q));
            let c = m.center(r as u64) as i128;
            prop_assert!((c - x as i128).rem_euclid(q) == 0 && c.abs() <= q / 2);
        }
    }

    #[test]
    fn inverse_is_inverse() {
        let q = crate::ring::primes::ntt_primes(40, 1 << 10, 1, &[]).unwrap()[0];
        let m = Modulus::new(q);
        for a in [1u64, 2, 12345, q - 1] {
            assert_eq!(m.mul(a, m.inv(a)), 1);
        }
    }
}
