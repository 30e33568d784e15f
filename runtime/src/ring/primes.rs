//! NTT-friendly primes: q = 1 mod 2N, searched downwards from 2^bits, with a deterministic Miller-Rabin test.

use crate::error::RuntimeError;

/// Deterministic primality test for 64-bit integers (Miller-Rabin with the first 12 prime bases, which is
/// exact below 3.3e24).
pub fn is_prime(n: u64) -> bool {
    const BASES: [u64; 12] = [2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37];
    if n < 2 {
        return false;
    }
    for p in BASES {
        if n.is_multiple_of(p) {
            return n == p;
        }
    }
    let mulmod = |a: u64, b: u64| ((a as u128 * b as u128) % n as u128) as u64;
    let powmod = |mut b: u64, mut e: u64| {
        let mut acc = 1u64;
        while e > 0 {
            if e & 1 == 1 {
                acc = mulmod(acc, b);
            }
            b = mulmod(b, b);
            e >>= 1;
        }
        acc
    };
    let s = (n - 1).trailing_zeros();
    let d = (n - 1) >> s;
    'bases: for a in BASES {
        let mut x = powmod(a, d);
        if x == 1 || x == n - 1 {
            continue;
        }
        for _ in 1..s {
            x = mulmod(x, x);
            if x == n - 1 {
                continue 'bases;
            }
        }
        return false;
    }
    true
}

/// `count` distinct primes q = 1 mod 2n with exactly `bits` bits, the largest first, skipping `exclude`.
pub fn ntt_primes(
    bits: u32,
    n: usize,
    count: usize,
    exclude: &[u64],
) -> Result<Vec<u64>, RuntimeError> {
    let step = 2 * n as u64;
    let lower = 1u64 << (bits - 1);
    // Largest candidate below 2^bits that is 1 mod 2n.
    let mut candidate = ((1u64 << bits) - 1) / step * step + 1;
    let mut found = Vec::with_capacity(count);
    while found.len() < count {
        if candidate <= lower {
            return Err(RuntimeError::NotEnoughPrimes {
                bits,
                n,
                wanted: count,
                found: found.len(),
            });
        }
        if !exclude.contains(&candidate) && is_prime(candidate) {
            found.push(candidate);
        }
        candidate -= step;
    }
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn naive_is_prime(n: u64) -> bool {
        n >= 2
            && (2..)
                .take_while(|d| d * d <= n)
                .all(|d| !n.is_multiple_of(d))
    }

    proptest! {
        #[test]
        fn matches_trial_division(n in 0u64..2_000_000) {
            prop_assert_eq!(is_prime(n), naive_is_prime(n));
        }
    }

    #[test]
    fn known_values() {
        assert!(is_prime((1 << 61) - 1)); // Mersenne prime M61
        assert!(!is_prime(3_215_031_751)); // strong pseudoprime to bases 2, 3, 5, 7
        assert!(!is_prime((1u64 << 62) - 1));
    }

    #[test]
    fn primes_are_ntt_friendly_and_distinct() {
        let n = 1 << 12;
        let ps = ntt_primes(40, n, 5, &[]).unwrap();
        for w in ps.windows(2) {
            assert!(w[0] > w[1]);
        }
        for &p in &ps {
            assert!(is_prime(p) && p % (2 * n as u64) == 1 && p >> 39 == 1);
        }
        let more = ntt_primes(40, n, 2, &ps[..1]).unwrap();
        assert_eq!(more[0], ps[1]);
    }
}
