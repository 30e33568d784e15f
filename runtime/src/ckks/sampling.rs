//! Sampling from a CSPRNG (ChaCha20 seeded from the operating system): uniform residues, ternary and
//! sparse ternary secrets, and the discrete Gaussian error.
//!
//! The Gaussian is a rounded continuous Gaussian (Box-Muller on 53-bit uniforms) with rejection beyond
//! 6 sigma, as Lattigo and SEAL do for sigma = 3.2.
//!
//! **The seeded uniform polynomials** (the `a` halves of public and switching keys, which files store as
//! a 32-byte seed, and each fresh encryption's `a`) are expanded with ChaCha12, one stream per
//! (polynomial, limb), since key-file format version 3. Until then they were ChaCha20, one stream per
//! polynomial, drawn residue by residue: a server re-expands every key it reads, and that expansion was
//! a third of a key's load (bundled model: 202 window-key reads, 15.8 s a frame). Why ChaCha12 is enough
//! here: the seed is public (it is in the file) and so is `a`; what RLWE needs is only that `a` is not
//! structured with respect to the secret, i.e. that the expansion behaves like a random function of
//! the seed, the role SHAKE128 plays for Kyber's matrix. The best published attacks on ChaCha reach 7
//! rounds (distinguishers and key recovery far above 2^128 work at 8); 12 rounds is the margin `rand`
//! chose for its standard CSPRNG (`StdRng`) and more than the 8 that Aumasson's "Too Much Crypto"
//! (2019) argues suffices. Secrets, errors and seeds still come from ChaCha20 seeded by the OS.
//! One stream per limb lets a key's limbs expand in parallel, and a key cut to a lower level expand
//! only the limbs it keeps (a limb's stream is named by its place in the chain, not in the polynomial).

use rand_chacha::{ChaCha12Rng, ChaCha20Rng};
use rand_core::{RngCore, SeedableRng};
use rayon::prelude::*;

use crate::error::RuntimeError;
use crate::ring::{Form, RingContext, RnsPoly};

/// A fresh ChaCha20 generator seeded by the operating system.
pub fn os_seeded_rng() -> Result<ChaCha20Rng, RuntimeError> {
    ChaCha20Rng::try_from_os_rng().map_err(|e| RuntimeError::Random(e.to_string()))
}

/// A fresh 32-byte seed from `rng`.
pub fn fresh_seed(rng: &mut ChaCha20Rng) -> [u8; 32] {
    let mut seed = [0u8; 32];
    rng.fill_bytes(&mut seed);
    seed
}

/// Uniform in [0, q) by rejection on the bit length of q.
#[inline]
fn uniform_below(rng: &mut impl RngCore, q: u64) -> u64 {
    let mask = u64::MAX >> q.leading_zeros();
    loop {
        let x = rng.next_u64() & mask;
        if x < q {
            return x;
        }
    }
}

/// The chain place of a P limb in a limb's stream name: q_i is i, p_j is `P_LIMB_BASE + j`.
const P_LIMB_BASE: u64 = 1 << 16;

/// The ChaCha12 stream of one limb: polynomial `stream` (a switching key's digit) in the high 32
/// bits, the limb's place in the chain (`P_LIMB_BASE`) in the low.
fn limb_stream(stream: u64, place: u64) -> u64 {
    (stream << 32) | place
}

/// Draw words per `fill_bytes` call (4 KiB).
const DRAW_WORDS: usize = 512;

/// Fills `out` with residues uniform below `q` from stream `stream` of `seed`: the stream's bytes read
/// as little-endian u64 words, each masked to q's bit length and kept if below q (rejection).
fn fill_uniform(seed: &[u8; 32], stream: u64, q: u64, out: &mut [u64]) {
    let mut rng = ChaCha12Rng::from_seed(*seed);
    rng.set_stream(stream);
    let mask = u64::MAX >> q.leading_zeros();
    let mut bytes = [0u8; DRAW_WORDS * 8];
    let mut filled = 0;
    while filled < out.len() {
        rng.fill_bytes(&mut bytes);
        for w in bytes.chunks_exact(8) {
            let mut b = [0u8; 8];
            b.copy_from_slice(w);
            let x = u64::from_le_bytes(b) & mask;
            if x < q {
                out[filled] = x;
                filled += 1;
                if filled == out.len() {
                    return;
                }
            }
        }
    }
}

/// A uniform polynomial, regenerated identically from `seed` (the compressed half of keys). Its values are
/// taken as NTT evaluations directly (uniform either way). Each limb is its own stream
/// (`limb_stream(stream, place)`, see `fill_uniform`), so the limbs expand in parallel and the q-prefix
/// of a polynomial (with the same P limbs) is the polynomial of fewer q limbs: a key cut to a lower
/// level is the key expanded at that level.
pub fn uniform_poly_from_seed(
    ring: &RingContext,
    seed: &[u8; 32],
    stream: u64,
    q_len: usize,
    p_len: usize,
) -> RnsPoly {
    let n = ring.n();
    // Written in full below.
    let mut a = RnsPoly::pooled_uninit(n, q_len, p_len, Form::Ntt);
    a.data_mut()
        .par_chunks_mut(n)
        .enumerate()
        .for_each(|(i, limb)| {
            let place = if i < q_len {
                i as u64
            } else {
                P_LIMB_BASE + (i - q_len) as u64
            };
            fill_uniform(
                seed,
                limb_stream(stream, place),
                ring.modulus(q_len, i).value(),
                limb,
            );
        });
    a
}

/// `uniform_poly_from_seed` of streams 0..count, side by side (a switching key's digits).
pub fn uniform_polys_from_seed(
    ring: &RingContext,
    seed: &[u8; 32],
    count: usize,
    q_len: usize,
    p_len: usize,
) -> Vec<RnsPoly> {
    (0..count as u64)
        .into_par_iter()
        .map(|d| uniform_poly_from_seed(ring, seed, d, q_len, p_len))
        .collect()
}

/// A uniform polynomial from `rng`, NTT form.
pub fn uniform_poly(
    ring: &RingContext,
    rng: &mut ChaCha20Rng,
    q_len: usize,
    p_len: usize,
) -> RnsPoly {
    let seed = fresh_seed(rng);
    uniform_poly_from_seed(ring, &seed, 0, q_len, p_len)
}

/// Coefficients uniform in {-1, 0, 1}.
pub fn ternary(rng: &mut ChaCha20Rng, n: usize) -> Vec<i64> {
    // Rejection keeps the three values exactly equiprobable.
    // [0, LIMIT) has a multiple of 3 elements.
    const LIMIT: u32 = u32::MAX / 3 * 3;
    (0..n)
        .map(|_| loop {
            let x = rng.next_u32();
            if x < LIMIT {
                break (x % 3) as i64 - 1;
            }
        })
        .collect()
}

/// Exactly `h` nonzero coefficients, each +-1 with equal probability, at uniformly chosen positions.
pub fn sparse_ternary(rng: &mut ChaCha20Rng, n: usize, h: usize) -> Vec<i64> {
    let mut positions: Vec<usize> = (0..n).collect();
    let mut out = vec![0i64; n];
    for k in 0..h.min(n) {
        let j = k + uniform_below(rng, (n - k) as u64) as usize;
        positions.swap(k, j);
        out[positions[k]] = if rng.next_u32() & 1 == 0 { 1 } else { -1 };
    }
    out
}

/// Rounded Gaussian with standard deviation `sigma`, rejected beyond 6 sigma.
pub fn gaussian(rng: &mut ChaCha20Rng, n: usize, sigma: f64) -> Vec<i64> {
    let bound = 6.0 * sigma;
    let unit = |rng: &mut ChaCha20Rng| ((rng.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        let (u1, u2) = (unit(rng), unit(rng));
        let r = sigma * (-2.0 * u1.ln()).sqrt();
        let theta = 2.0 * std::f64::consts::PI * u2;
        for x in [r * theta.cos(), r * theta.sin()] {
            if x.abs() <= bound && out.len() < n {
                out.push(x.round() as i64);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distributions_have_the_stated_shape() {
        let mut rng = os_seeded_rng().unwrap();
        let n = 1 << 14;
        let t = ternary(&mut rng, n);
        let counts = [-1i64, 0, 1].map(|v| t.iter().filter(|&&x| x == v).count() as f64 / n as f64);
        // Each value has probability 1/3; 6 standard deviations of a binomial at n = 2^14 is about 0.022.
        assert!(
            counts.iter().all(|c| (c - 1.0 / 3.0).abs() < 0.022),
            "{counts:?}"
        );
        let s = sparse_ternary(&mut rng, n, 192);
        assert_eq!(s.iter().filter(|&&x| x != 0).count(), 192);
        let g = gaussian(&mut rng, n, 3.2);
        let var = g.iter().map(|&x| (x * x) as f64).sum::<f64>() / n as f64;
        // Rounding adds 1/12 to the variance 10.24; 8% relative tolerance is > 6 standard errors here.
        assert!(
            (var - (10.24 + 1.0 / 12.0)).abs() < 0.08 * 10.3,
            "variance {var}"
        );
        assert!(g.iter().all(|&x| x.abs() <= 19));
    }

    #[test]
    fn seeded_polynomials_are_reproducible() {
        let ring = RingContext::new(
            64,
            &crate::ring::primes::ntt_primes(40, 64, 2, &[]).unwrap(),
            &[],
        )
        .unwrap();
        let seed = [7u8; 32];
        let a = uniform_poly_from_seed(&ring, &seed, 3, 2, 0);
        assert_eq!(a, uniform_poly_from_seed(&ring, &seed, 3, 2, 0));
        assert_ne!(a, uniform_poly_from_seed(&ring, &seed, 4, 2, 0));
    }

    /// The expansion is the one the format names (per limb, ChaCha12 stream `limb << 0 | poly << 32`,
    /// its bytes as little-endian words, masked and rejected), also in pooled buffers, in parallel and
    /// side by side, and a q-prefix with the P limbs is the polynomial expanded with fewer q limbs: key
    /// files store only the seed, so the expansion must never change. Primes of 30-61 bits (rejection
    /// rates from ~0 to ~1/2).
    #[test]
    fn expansion_is_the_per_limb_one() {
        let n = 1 << 11;
        let mut q = crate::ring::primes::ntt_primes(61, n, 1, &[]).unwrap();
        q.extend(crate::ring::primes::ntt_primes(30, n, 2, &[]).unwrap());
        // Just above 2^40: about half the draws are rejected.
        let step = 2 * n as u64;
        let above = ((1u64 << 40) / step + 1..)
            .map(|k| k * step + 1)
            .find(|&c| crate::ring::primes::is_prime(c))
            .unwrap();
        q.push(above);
        q.extend(crate::ring::primes::ntt_primes(50, n, 2, &[]).unwrap());
        let p = crate::ring::primes::ntt_primes(60, n, 2, &q).unwrap();
        let ring = RingContext::new(n, &q, &p).unwrap();
        for (seed, stream) in [([1u8; 32], 0u64), ([9u8; 32], 4)] {
            let mut want = Vec::new();
            for i in 0..q.len() + p.len() {
                let m = ring.modulus(q.len(), i).value();
                let place = if i < q.len() {
                    i as u64
                } else {
                    (1 << 16) + (i - q.len()) as u64
                };
                // Per draw, independently of the buffered fill.
                let mut rng = ChaCha12Rng::from_seed(seed);
                rng.set_stream((stream << 32) | place);
                want.extend((0..n).map(|_| uniform_below(&mut rng, m)));
            }
            let got = uniform_poly_from_seed(&ring, &seed, stream, q.len(), p.len());
            assert_eq!(got.data(), want.as_slice(), "stream {stream}");
            let all = uniform_polys_from_seed(&ring, &seed, 5, q.len(), p.len());
            assert_eq!(all[stream as usize], got);
            // Fewer q limbs: the prefix, with the same P limbs.
            let short = uniform_poly_from_seed(&ring, &seed, stream, 3, p.len());
            assert_eq!(short, got.q_prefix_with_p(3), "stream {stream}");
        }
    }
}
