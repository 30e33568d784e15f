//! Ring-layer tests: NTT round trips and products against naive negacyclic convolution, automorphisms in
//! NTT form against the coefficient-form definition.

use proptest::prelude::*;

use super::automorphism::*;
use super::harvey::HarveyNtt;
use super::modulus::Modulus;
use super::ntt::NttPlan;
use super::primes::ntt_primes;

fn naive_negacyclic(a: &[u64], b: &[u64], m: &Modulus) -> Vec<u64> {
    let n = a.len();
    let mut out = vec![0u64; n];
    for (i, &ai) in a.iter().enumerate() {
        for (j, &bj) in b.iter().enumerate() {
            let p = m.mul(ai, bj);
            let k = i + j;
            if k < n {
                out[k] = m.add(out[k], p);
            } else {
                out[k - n] = m.sub(out[k - n], p);
            }
        }
    }
    out
}

fn prime(bits: u32, n: usize) -> u64 {
    ntt_primes(bits, n, 1, &[]).unwrap()[0]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn ntt_round_trip(seed in any::<u64>(), bits in prop::sample::select(vec![30u32, 40, 49, 50, 55, 60]), log_n in 4u32..11) {
        let n = 1usize << log_n;
        let q = prime(bits, n);
        let plan = NttPlan::new(n, q).unwrap();
        let mut state = seed;
        let a: Vec<u64> = (0..n).map(|_| { state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); state % q }).collect();
        let mut b = a.clone();
        plan.forward(&mut b);
        prop_assert!(b.iter().all(|&x| x < q));
        plan.inverse(&mut b);
        prop_assert_eq!(&a, &b);
        let harvey = HarveyNtt::new(n, q).unwrap();
        let mut c = a.clone();
        harvey.forward(&mut c);
        harvey.inverse(&mut c);
        prop_assert_eq!(&a, &c);
    }

    #[test]
    fn ntt_products_are_negacyclic_convolutions(seed in any::<u64>(), bits in prop::sample::select(vec![40u32, 50, 60])) {
        let n = 64;
        let q = prime(bits, n);
        let m = Modulus::new(q);
        let mut state = seed;
        let mut next = || { state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); (state >> 3) % q };
        let a: Vec<u64> = (0..n).map(|_| next()).collect();
        let b: Vec<u64> = (0..n).map(|_| next()).collect();
        let expected = naive_negacyclic(&a, &b, &m);
        let plan = NttPlan::new(n, q).unwrap();
        let (mut fa, mut fb) = (a.clone(), b.clone());
        plan.forward(&mut fa);
        plan.forward(&mut fb);
        let mut prod: Vec<u64> = fa.iter().zip(&fb).map(|(&x, &y)| m.mul(x, y)).collect();
        plan.inverse(&mut prod);
        prop_assert_eq!(&prod, &expected);
        let harvey = HarveyNtt::new(n, q).unwrap();
        let (mut ha, mut hb) = (a, b);
        harvey.forward(&mut ha);
        harvey.forward(&mut hb);
        let mut hprod: Vec<u64> = ha.iter().zip(&hb).map(|(&x, &y)| m.mul(x, y)).collect();
        harvey.inverse(&mut hprod);
        prop_assert_eq!(&hprod, &expected);
    }
}

#[test]
fn ntt_automorphism_matches_coefficient_definition() {
    let n = 256;
    for bits in [40u32, 50, 59] {
        let q = prime(bits, n);
        let m = Modulus::new(q);
        let plan = NttPlan::new(n, q).unwrap();
        let exps = plan.eval_exponents();
        let a: Vec<u64> = (0..n as u64).map(|i| (i * i * 7919 + 13) % q).collect();
        for g in [
            galois_element_for_rotation(1, n),
            galois_element_for_rotation(-3, n),
            galois_element_for_conjugation(n),
        ] {
            let mut expected = vec![0u64; n];
            automorphism_coeff(&a, g, &m, &mut expected);
            let mut fa = a.clone();
            plan.forward(&mut fa);
            let perm = ntt_permutation(&exps, g);
            let mut out = vec![0u64; n];
            permute_ntt(&fa, &perm, &mut out);
            plan.inverse(&mut out);
            assert_eq!(out, expected, "bits {bits} g {g}");
        }
    }
}

#[test]
fn evaluation_exponents_agree_across_primes() {
    // The key switching code computes one permutation per Galois element and uses it on every limb.
    let n = 1 << 10;
    let first = NttPlan::new(n, prime(50, n)).unwrap().eval_exponents();
    for bits in [30u32, 40, 45, 55, 60] {
        assert_eq!(
            NttPlan::new(n, prime(bits, n)).unwrap().eval_exponents(),
            first,
            "bits {bits}"
        );
    }
}

#[test]
fn rotation_elements_are_powers_of_five() {
    let n = 1 << 10;
    assert_eq!(galois_element_for_rotation(0, n), 1);
    assert_eq!(galois_element_for_rotation(1, n), 5);
    assert_eq!(galois_element_for_rotation(2, n), 25);
    let g = galois_element_for_rotation(-1, n);
    assert_eq!(g * 5 % (2 * n as u64), 1);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(16))]

    /// The element-wise loops visit every word of every limb of every polynomial exactly once, in
    /// chunks that say which polynomial, limb and words they hold, under the limb's own modulus; on one
    /// and two threads, for shapes that split limbs (few limbs) and shapes that do not.
    #[test]
    fn chunked_loops_cover_every_word_once(
        shapes in prop::collection::vec((1usize..5, 0usize..3), 1..4),
        threads in 1usize..3,
    ) {
        use super::poly::{Form, RingContext, RnsPoly};
        let n = 1 << 12;
        let q = ntt_primes(40, n, 4, &[]).unwrap();
        let p = ntt_primes(50, n, 2, &[]).unwrap();
        let ring = RingContext::new(n, &q, &p).unwrap();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let mut polys: Vec<RnsPoly> = shapes
            .iter()
            .map(|&(q_len, p_len)| RnsPoly::zero(n, q_len, p_len, Form::Ntt))
            .collect();
        // Each word gets 1 + its own (poly, limb, index) code plus the modulus it was handed.
        pool.install(|| {
            ring.for_each_chunk_of(&mut polys, |k, i, words, m, chunk| {
                assert_eq!(chunk.len(), words.len());
                for (x, j) in chunk.iter_mut().zip(words) {
                    *x += 1 + ((k * 16 + i) * n + j) as u64 + m.value();
                }
            });
        });
        for (k, poly) in polys.iter().enumerate() {
            for i in 0..poly.limbs() {
                let m = ring.modulus(poly.q_len(), i).value();
                for (j, &x) in poly.limb(i).iter().enumerate() {
                    prop_assert_eq!(x, 1 + ((k * 16 + i) * n + j) as u64 + m);
                }
            }
        }
        let limbs: usize = shapes.iter().map(|&(a, b)| a + b).sum();
        let pieces = pool.install(|| ring.pieces_per_limb(limbs));
        prop_assert!(pieces.is_power_of_two() && n / pieces >= 1 << 10);
        prop_assert!(limbs * pieces >= (8 * threads).min(limbs * 4));
    }
}
