//! CKKS precision and safety tests at small, insecure sizes (explicit opt-in), and one N = 2^16 test that
//! runs only in release builds (`cargo test --release`).
//!
//! Precision is -log2(max |decrypted - reference|) over all slots, values of modulus <= 1. Fresh noise is
//! about sqrt(N) * sigma * a few ~ 2^8..2^10 against a 2^40 scale, so fresh ciphertexts give ~30 bits;
//! each rescale adds rounding noise of the same order, and key switching adds less (P >= each digit).
//! The thresholds below leave 3-6 bits of margin under those estimates. Public-key encryption noise is
//! e_0 + e u + e_1 s with norm ~ sigma * sqrt(2N/3) * sqrt(N) in the slots: about 2^-25 of a 2^40 scale at
//! N = 2^11, so rotation tests there ask for 21 bits; a sum of 8 rotated copies, 18 bits (8x the error).

use num_complex::Complex64;

use super::*;
use crate::error::RuntimeError;
use fhec_ir::ckks_params::AllowInsecure;

struct Kit {
    params: Parameters,
    encoder: Encoder,
    encryptor: Encryptor,
    decryptor: Decryptor,
    eval: Evaluator,
}

fn kit(name: &str, rotations: &[i64]) -> Kit {
    let params = Parameters::preset(name, AllowInsecure::YesForTestsOnly).unwrap();
    let mut kg = KeyGenerator::new(&params).unwrap();
    let pk = kg.public_key();
    let keys = kg.evaluation_keys(rotations, true);
    let encoder = Encoder::new(&params);
    let encryptor = Encryptor::new(&params, pk).unwrap();
    let decryptor = Decryptor::new(kg.into_secret_key()).unwrap();
    let eval = Evaluator::new(&params, keys).unwrap();
    Kit {
        params,
        encoder,
        encryptor,
        decryptor,
        eval,
    }
}

/// Deterministic values in the unit disc.
fn values(n: usize, salt: u64) -> Vec<Complex64> {
    let mut s = salt.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    (0..n)
        .map(|_| Complex64::new(next(), next()) * 0.7)
        .collect()
}

fn bits(got: &[Complex64], want: &[Complex64]) -> f64 {
    let err = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    -err.max(1e-300).log2()
}

impl Kit {
    fn encrypt(&mut self, v: &[Complex64]) -> Ciphertext {
        let pt = self
            .encoder
            .encode_complex(
                v,
                self.params.slots(),
                self.params.max_level(),
                self.params.default_scale(),
            )
            .unwrap();
        self.encryptor.encrypt(&pt).unwrap()
    }
    fn decrypt(&self, ct: &Ciphertext) -> Vec<Complex64> {
        self.encoder
            .decode_complex(&self.decryptor.decrypt(ct).unwrap())
            .unwrap()
    }
}

#[test]
fn encoder_matches_the_canonical_embedding() {
    let params =
        Parameters::preset("TEST_INSECURE_N10_L4", AllowInsecure::YesForTestsOnly).unwrap();
    let enc = Encoder::new(&params);
    let n = params.n();
    let v = values(n / 2, 1);
    let pt = enc.encode_complex(&v, n / 2, 2, 2f64.powi(40)).unwrap();
    let coeffs = enc.poly_to_f64(pt.poly());
    // Slot j is m(zeta^(5^j)) / scale with zeta = exp(i pi / N): evaluate the polynomial directly.
    let mut g = 1u64;
    let mut direct = Vec::new();
    for _ in 0..n / 2 {
        let zeta = Complex64::from_polar(1.0, std::f64::consts::PI * g as f64 / n as f64);
        let mut acc = Complex64::new(0.0, 0.0);
        let mut pow = Complex64::new(1.0, 0.0);
        for &c in &coeffs {
            acc += pow * c;
            pow *= zeta;
        }
        direct.push(acc / pt.scale());
        g = g * 5 % (2 * n as u64);
    }
    // Rounding the coefficients to integers costs ~ sqrt(N)/2 / 2^40 ~ 2^-36; allow 2^-32.
    assert!(bits(&direct, &v) > 32.0, "{}", bits(&direct, &v));
    assert!(bits(&enc.decode_complex(&pt).unwrap(), &v) > 32.0);
}

#[test]
fn sparse_slots_round_trip_and_replicate() {
    let params =
        Parameters::preset("TEST_INSECURE_N10_L4", AllowInsecure::YesForTestsOnly).unwrap();
    let enc = Encoder::new(&params);
    let v = values(16, 2);
    let pt = enc.encode_complex(&v, 16, 1, 2f64.powi(40)).unwrap();
    assert!(bits(&enc.decode_complex(&pt).unwrap(), &v) > 32.0);
    // The same polynomial read with N/2 slots shows the 16 values repeated.
    let mut wide = pt.clone();
    wide.slots = params.max_slots();
    let all = enc.decode_complex(&wide).unwrap();
    let repeated: Vec<Complex64> = (0..all.len()).map(|j| v[j % 16]).collect();
    assert!(bits(&all, &repeated) > 32.0);
    assert!(matches!(
        enc.encode_complex(&v, 24, 1, 1e12),
        Err(RuntimeError::SlotCount { .. })
    ));
    assert!(matches!(
        enc.encode_complex(&values(32, 3), 16, 1, 1e12),
        Err(RuntimeError::TooManyValues { .. })
    ));
}

#[test]
fn huge_scales_encode_exactly() {
    // Coefficients near 2^75 exceed i64: the encoder splits the float, the decoder reconstructs by Garner.
    let params =
        Parameters::preset("TEST_INSECURE_N10_L4", AllowInsecure::YesForTestsOnly).unwrap();
    let enc = Encoder::new(&params);
    let v = values(params.slots(), 4);
    let pt = enc
        .encode_complex(&v, params.slots(), 4, 2f64.powi(75))
        .unwrap();
    // Relative precision is limited by f64 (53 bits) in the FFT: ~ 2^-45 absolute for |v| < 1.
    assert!(bits(&enc.decode_complex(&pt).unwrap(), &v) > 44.0);
}

#[test]
fn encrypt_decrypt_public_and_secret_key() {
    let mut k = kit("TEST_INSECURE_N10_L4", &[]);
    let v = values(k.params.slots(), 5);
    let ct = k.encrypt(&v);
    // Public-key noise e_0 + e u + e_1 s has a slot standard deviation of about
    // 3.2 * sqrt(2N/3) * sqrt(N) ~ 2^11.4 at N = 2^10, i.e. 2^-28.6 of the 2^40 scale; the maximum over
    // 512 slots lies a few deviations out (a random run once gave 25.9 bits against a 26-bit threshold),
    // so ask for 24 bits: 2^-24 is ~ 25 deviations, which the key's randomness does not reach.
    assert!(bits(&k.decrypt(&ct), &v) > 24.0);
    let pt = k
        .encoder
        .encode_complex(&v, k.params.slots(), 2, k.params.default_scale())
        .unwrap();
    let ct = k.decryptor.encrypt_symmetric(&pt).unwrap();
    assert_eq!(ct.level(), 2);
    assert!(bits(&k.decrypt(&ct), &v) > 26.0);
}

#[test]
fn additive_operations() {
    let mut k = kit("TEST_INSECURE_N10_L4", &[]);
    let (a, b) = (values(k.params.slots(), 6), values(k.params.slots(), 7));
    let (ca, cb) = (k.encrypt(&a), k.encrypt(&b));
    let sum: Vec<_> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
    let diff: Vec<_> = a.iter().zip(&b).map(|(x, y)| x - y).collect();
    let neg: Vec<_> = a.iter().map(|x| -x).collect();
    assert!(bits(&k.decrypt(&k.eval.add(&ca, &cb).unwrap()), &sum) > 25.0);
    assert!(bits(&k.decrypt(&k.eval.sub(&ca, &cb).unwrap()), &diff) > 25.0);
    assert!(bits(&k.decrypt(&k.eval.neg(&ca).unwrap()), &neg) > 25.0);
    let pb = k
        .encoder
        .encode_complex(&b, k.params.slots(), ca.level(), ca.scale())
        .unwrap();
    let mut c = ca.clone();
    k.eval.add_plain_assign(&mut c, &pb).unwrap();
    assert!(bits(&k.decrypt(&c), &sum) > 25.0);
    k.eval.sub_plain_assign(&mut c, &pb).unwrap();
    assert!(bits(&k.decrypt(&c), &a) > 25.0);
    let mut c = ca.clone();
    let cst = Complex64::new(0.25, -0.5);
    k.eval.add_const_assign(&mut c, cst).unwrap();
    let want: Vec<_> = a.iter().map(|x| x + cst).collect();
    assert!(bits(&k.decrypt(&c), &want) > 25.0);
}

#[test]
fn multiplications_and_rescale() {
    let mut k = kit("TEST_INSECURE_N10_L4", &[]);
    let (a, b) = (values(k.params.slots(), 8), values(k.params.slots(), 9));
    let (ca, cb) = (k.encrypt(&a), k.encrypt(&b));
    let prod: Vec<_> = a.iter().zip(&b).map(|(x, y)| x * y).collect();
    // ct x ct with relinearisation and rescale: rescale rounding (~2^-30) dominates; 22 bits is safe.
    let c = k.eval.mul_relin_rescale(&ca, &cb).unwrap();
    assert_eq!(c.level(), k.params.max_level() - 1);
    assert!(
        bits(&k.decrypt(&c), &prod) > 22.0,
        "{}",
        bits(&k.decrypt(&c), &prod)
    );
    // A product plus a term at the product's scale, through one fused ModDown + rescale: the same bar
    // (the addend's own encryption noise is at the product's scale, divided by q_level with the rest).
    let c_vals = values(k.params.slots(), 10);
    let addend_pt = k
        .encoder
        .encode_complex(
            &c_vals,
            k.params.slots(),
            ca.level(),
            ca.scale() * cb.scale(),
        )
        .unwrap();
    let addend = k.encryptor.encrypt(&addend_pt).unwrap();
    let fused = k.eval.mul_relin_rescale_add(&ca, &cb, &addend).unwrap();
    let want: Vec<_> = prod.iter().zip(&c_vals).map(|(p, c)| p + c).collect();
    assert_eq!(fused.level(), c.level());
    assert!(scales_close(fused.scale(), c.scale()));
    assert!(bits(&k.decrypt(&fused), &want) > 22.0);
    // An addend at another scale is refused.
    assert!(matches!(
        k.eval.mul_relin_rescale_add(&ca, &cb, &ca),
        Err(RuntimeError::ScaleMismatch { .. })
    ));
    // Without relinearisation the degree-2 ciphertext still decrypts.
    let c2 = k.eval.mul_no_relin(&ca, &cb).unwrap();
    assert_eq!(c2.degree(), 2);
    assert!(bits(&k.decrypt(&k.eval.rescale(&c2).unwrap()), &prod) > 22.0);
    // Plaintext product.
    let pb = k
        .encoder
        .encode_complex(&b, k.params.slots(), ca.level(), k.params.default_scale())
        .unwrap();
    let c = k
        .eval
        .rescale(&k.eval.mul_plain(&ca, &pb).unwrap())
        .unwrap();
    assert!(bits(&k.decrypt(&c), &prod) > 22.0);
    // Complex and real constants, rounded at scale q_level, so the rescale restores the scale exactly.
    let cst = Complex64::new(-0.3, 0.8);
    let c = k
        .eval
        .rescale(&k.eval.mul_const(&ca, cst).unwrap())
        .unwrap();
    assert!(scales_close(c.scale(), ca.scale()));
    let want: Vec<_> = a.iter().map(|x| x * cst).collect();
    assert!(bits(&k.decrypt(&c), &want) > 22.0);
    let c = k
        .eval
        .rescale(&k.eval.mul_const_real(&ca, 1.75).unwrap())
        .unwrap();
    let want: Vec<_> = a.iter().map(|x| x * 1.75).collect();
    assert!(bits(&k.decrypt(&c), &want) > 22.0);
    let mut c = ca.clone();
    k.eval.mul_integer_assign(&mut c, -3).unwrap();
    let want: Vec<_> = a.iter().map(|x| x * -3.0).collect();
    assert!(bits(&k.decrypt(&c), &want) > 22.0);
}

fn scales_close(a: f64, b: f64) -> bool {
    ((a - b) / a).abs() < 1e-12
}

#[test]
fn depth_uses_every_level() {
    // x^(2^L) by repeated squaring down to level 0: each level costs ~1 bit of the 2^-20s noise budget.
    let mut k = kit("TEST_INSECURE_N10_L4", &[]);
    let a: Vec<Complex64> = values(k.params.slots(), 10)
        .iter()
        .map(|x| x / x.norm().max(1e-3) * 0.95)
        .collect();
    let mut ct = k.encrypt(&a);
    let mut want = a.clone();
    for _ in 0..k.params.max_level() {
        ct = k.eval.mul_relin_rescale(&ct, &ct).unwrap();
        want.iter_mut().for_each(|x| *x = *x * *x);
    }
    assert_eq!(ct.level(), 0);
    assert!(
        bits(&k.decrypt(&ct), &want) > 17.0,
        "{}",
        bits(&k.decrypt(&ct), &want)
    );
    assert!(matches!(
        k.eval.rescale(&ct),
        Err(RuntimeError::LevelTooLow { .. })
    ));
}

#[test]
fn rotations_conjugation_hoisting_and_sums() {
    let mut k = kit("TEST_INSECURE_N11_L6", &[1, -1, 3, 2, 4, 8]);
    let slots = k.params.slots();
    let a = values(slots, 11);
    let ca = k.encrypt(&a);
    let rot = |r: i64| -> Vec<Complex64> {
        (0..slots)
            .map(|j| a[(j as i64 + r).rem_euclid(slots as i64) as usize])
            .collect()
    };
    for r in [1i64, -1, 3] {
        let c = k.eval.rotate(&ca, r).unwrap();
        assert!(
            bits(&k.decrypt(&c), &rot(r)) > 21.0,
            "rotation {r}: {}",
            bits(&k.decrypt(&c), &rot(r))
        );
    }
    let hoisted = k.eval.rotate_hoisted(&ca, &[0, 1, 3, -1]).unwrap();
    for (c, r) in hoisted.iter().zip([0i64, 1, 3, -1]) {
        assert!(bits(&k.decrypt(c), &rot(r)) > 21.0, "hoisted rotation {r}");
    }
    let conj: Vec<Complex64> = a.iter().map(|x| x.conj()).collect();
    assert!(bits(&k.decrypt(&k.eval.conjugate(&ca).unwrap()), &conj) > 21.0);
    // After a rescale (lower level) rotations still work.
    let sq = k.eval.mul_relin_rescale(&ca, &ca).unwrap();
    let want: Vec<Complex64> = rot(1).iter().map(|x| x * x).collect();
    assert!(bits(&k.decrypt(&k.eval.rotate(&sq, 1).unwrap()), &want) > 20.0);
    let summed = k.eval.rotate_and_sum(&ca, 8).unwrap();
    let want: Vec<Complex64> = (0..slots)
        .map(|j| (0..8).map(|t| a[(j + t) % slots]).sum())
        .collect();
    assert!(bits(&k.decrypt(&summed), &want) > 18.0);
    assert!(matches!(
        k.eval.rotate(&ca, 5),
        Err(RuntimeError::MissingGaloisKey { .. })
    ));
}

#[test]
fn mismatches_are_errors() {
    let mut k = kit("TEST_INSECURE_N10_L4", &[]);
    let a = values(k.params.slots(), 12);
    let ca = k.encrypt(&a);
    let low = k.eval.drop_level(&ca, 2).unwrap();
    assert_eq!(low.level(), 2);
    assert!(matches!(
        k.eval.add(&ca, &low),
        Err(RuntimeError::LevelMismatch { .. })
    ));
    assert!(matches!(
        k.eval.mul(&ca, &low),
        Err(RuntimeError::LevelMismatch { .. })
    ));
    let mut other = ca.clone();
    k.eval.set_scale(&mut other, ca.scale() * 2.0).unwrap();
    assert!(matches!(
        k.eval.add(&ca, &other),
        Err(RuntimeError::ScaleMismatch { .. })
    ));
    assert!(matches!(
        k.eval.drop_level(&low, 3),
        Err(RuntimeError::LevelTooHigh { .. })
    ));
    // Dropping levels keeps the message.
    assert!(bits(&k.decrypt(&low), &a) > 25.0);
    // Keys and ciphertexts from other parameters are refused.
    let other_params =
        Parameters::preset("TEST_INSECURE_N11_L6", AllowInsecure::YesForTestsOnly).unwrap();
    let mut kg = KeyGenerator::new(&other_params).unwrap();
    assert!(matches!(
        Evaluator::new(&k.params, kg.evaluation_keys(&[], false)),
        Err(RuntimeError::ForeignOperand { .. })
    ));
    assert!(matches!(
        Encryptor::new(&k.params, kg.public_key()),
        Err(RuntimeError::ForeignOperand { .. })
    ));
    // Insecure presets need the explicit opt-in.
    assert!(matches!(
        Parameters::preset("TEST_INSECURE_N10_L4", AllowInsecure::No),
        Err(RuntimeError::Params(_))
    ));
}

/// The secure N = 2^16 preset end to end: mul+relin+rescale and one rotation. Release builds only.
#[cfg(not(debug_assertions))]
#[test]
fn secure_n16_precision() {
    let params = Parameters::preset("N16_L30", AllowInsecure::No).unwrap();
    assert!(params.security().secure_128);
    assert!(params.log_qp() <= 1772.0);
    let mut kg = KeyGenerator::new(&params).unwrap();
    let pk = kg.public_key();
    let keys = kg.evaluation_keys(&[1], false);
    let encoder = Encoder::new(&params);
    let mut encryptor = Encryptor::new(&params, pk).unwrap();
    let decryptor = Decryptor::new(kg.into_secret_key()).unwrap();
    let eval = Evaluator::new(&params, keys).unwrap();
    let slots = params.slots();
    let (a, b) = (values(slots, 13), values(slots, 14));
    let enc = |v: &[Complex64], e: &mut Encryptor| {
        e.encrypt(
            &encoder
                .encode_complex(v, slots, params.max_level(), params.default_scale())
                .unwrap(),
        )
        .unwrap()
    };
    let (ca, cb) = (enc(&a, &mut encryptor), enc(&b, &mut encryptor));
    let dec = |c: &Ciphertext| {
        encoder
            .decode_complex(&decryptor.decrypt(c).unwrap())
            .unwrap()
    };
    // Public-key encryption noise at N = 2^16: coefficient std sigma * sqrt(4N/3) ~ 2^9.9, slot std
    // ~ 2^9.9 * sqrt(N/2) ~ 2^17.4, maximum over 2^15 slots ~ 4.5 std ~ 2^19.6, against a 2^40 scale:
    // about 20 bits. Products of values in the unit disc keep about that; ask for 18 and 17.
    assert!(bits(&dec(&ca), &a) > 18.0, "{}", bits(&dec(&ca), &a));
    let prod: Vec<_> = a.iter().zip(&b).map(|(x, y)| x * y).collect();
    // The unfused path (mul, then rescale) reaches the same precision as the fused one.
    let unfused = eval.rescale(&eval.mul(&ca, &cb).unwrap()).unwrap();
    assert!(
        bits(&dec(&unfused), &prod) > 17.0,
        "{}",
        bits(&dec(&unfused), &prod)
    );
    let c = eval.mul_relin_rescale(&ca, &cb).unwrap();
    assert!(bits(&dec(&c), &prod) > 17.0, "{}", bits(&dec(&c), &prod));
    let r = eval.rotate(&c, 1).unwrap();
    let want: Vec<_> = (0..slots).map(|j| prod[(j + 1) % slots]).collect();
    assert!(bits(&dec(&r), &want) > 17.0, "{}", bits(&dec(&r), &want));
}

#[test]
fn level_truncated_keys_switch_at_every_level_up_to_theirs() {
    // N = 2^11, 7 q primes, alpha = 3: keys up to level 4 hold 5 q limbs and 2 digits (3 in full keys).
    let params =
        Parameters::preset("TEST_INSECURE_N11_L6", AllowInsecure::YesForTestsOnly).unwrap();
    let max = 4;
    let mut kg = KeyGenerator::new(&params).unwrap();
    let pk = kg.public_key();
    let keys = kg.evaluation_keys_up_to(&[1, -3], true, max);
    let full = kg.relin_key();
    assert_eq!(keys.relin.as_ref().unwrap().max_level(), max);
    assert_eq!(keys.relin.as_ref().unwrap().digits(), 2);
    assert_eq!(full.digits(), 3);
    // (5 + 3 limbs) x 2 digits against (7 + 3) x 3.
    assert_eq!(
        keys.relin.as_ref().unwrap().size_bytes() * 30,
        full.size_bytes() * 16
    );
    // The file round trip keeps the level, and the reloaded keys work (below).
    let keys = EvaluationKeys::from_bytes(&params, &keys.to_bytes()).unwrap();
    let mut k = Kit {
        encoder: Encoder::new(&params),
        encryptor: Encryptor::new(&params, pk).unwrap(),
        decryptor: Decryptor::new(kg.into_secret_key()).unwrap(),
        eval: Evaluator::new(&params, keys).unwrap(),
        params,
    };
    let slots = k.params.slots();
    let a = values(slots, 21);
    let top = k.encrypt(&a);
    let rot = |r: i64| -> Vec<Complex64> {
        (0..slots)
            .map(|j| a[(j as i64 + r).rem_euclid(slots as i64) as usize])
            .collect()
    };
    let square: Vec<Complex64> = a.iter().map(|x| x * x).collect();
    let conj: Vec<Complex64> = a.iter().map(|x| x.conj()).collect();
    for level in 0..=max {
        let ct = k.eval.drop_level(&top, level).unwrap();
        // Same thresholds as the full-key tests at this size (fresh public-key noise ~2^-25 dominates).
        for r in [1i64, -3] {
            let got = bits(&k.decrypt(&k.eval.rotate(&ct, r).unwrap()), &rot(r));
            assert!(got > 21.0, "level {level}, rotation {r}: {got} bits");
        }
        let got = bits(&k.decrypt(&k.eval.conjugate(&ct).unwrap()), &conj);
        assert!(got > 21.0, "level {level}, conjugation: {got} bits");
        if level == 0 {
            // q_0 (50 bits) cannot hold a 2^80 product: square at scale 2^24 instead. Fresh noise ~2^15
            // is 2^-9 at that scale and the product doubles it: 6 bits, against ~0 for a wrong key.
            let pt = k
                .encoder
                .encode_complex(&a, slots, 0, 2f64.powi(24))
                .unwrap();
            let ct = k.encryptor.encrypt(&pt).unwrap();
            let got = bits(&k.decrypt(&k.eval.mul(&ct, &ct).unwrap()), &square);
            assert!(got > 6.0, "level 0, mul+relin: {got} bits");
        } else {
            // Relinearised product without rescale: scale 2^80 fits Q_1 and above.
            let got = bits(&k.decrypt(&k.eval.mul(&ct, &ct).unwrap()), &square);
            assert!(got > 21.0, "level {level}, mul+relin: {got} bits");
            let c = k.eval.mul_relin_rescale(&ct, &ct).unwrap();
            assert_eq!(c.level(), level - 1);
            let got = bits(&k.decrypt(&c), &square);
            assert!(got > 21.0, "level {level}, mul+relin+rescale: {got} bits");
        }
    }
    // Above the keys' level: a clear error naming the key's level, never a wrong result.
    for level in max + 1..=k.params.max_level() {
        let ct = k.eval.drop_level(&top, level).unwrap();
        let err = k.eval.rotate(&ct, 1).unwrap_err();
        assert!(
            matches!(&err, RuntimeError::KeyLevelTooLow { what, key_level, ct_level, .. }
                if what == "rotation by 1" && *key_level == max && *ct_level == level)
                && err.to_string().contains(&format!("levels <= {max}"))
                && err.to_string().contains("regenerate the keys"),
            "{err}"
        );
        assert!(matches!(
            k.eval.mul_relin_rescale(&ct, &ct),
            Err(RuntimeError::KeyLevelTooLow { .. })
        ));
        assert!(matches!(
            k.eval.mul(&ct, &ct),
            Err(RuntimeError::KeyLevelTooLow { .. })
        ));
        assert!(matches!(
            k.eval.conjugate(&ct),
            Err(RuntimeError::KeyLevelTooLow { .. })
        ));
    }
}

/// The fused ModDown + rescale of `mul_relin_rescale` against `mul` then `rescale` at 60-bit primes and
/// scales near 2^60 (bootstrapping's EvalMod runs there; its A/B once saw 19.7 against 20.2 bits):
/// paired on the same ciphertexts over several operand pairs, the fused path must not be less precise.
/// The set-up makes the rescale's rounding the dominant error: secret-key encryption (fresh noise ~2^6.7
/// in the slots against a 2^45 scale) and a product at 2^90 divided by a 60-bit q_l, so the rounding
/// polynomial r_0 + r_1 s (|r| <= 1/2, slot std ~N/6 ~ 2^8.4) against the 2^30 result scale leaves ~19
/// bits at the worst slot. The unfused path rounds twice (ModDown, then the rescale), the fused one once (by P q_l, centred),
/// so the fused error is at most the unfused one. Tolerance: 0.3 bit on the mean over 8 pairs (the max
/// error over 1024 slots moves by ~0.2 bit between pairs).
#[test]
fn fused_rescale_matches_unfused_at_60_bit_primes() {
    use fhec_ir::ckks_params::{CkksParamsLiteral, SecretDistribution};
    let literal = CkksParamsLiteral {
        log_n: 11,
        log_q: vec![61, 60, 60, 60],
        log_p: vec![60, 60],
        log_default_scale: 60,
        log_slots: 10,
        secret: SecretDistribution::UniformTernary,
        error_std_dev: 3.2,
        dnum: 2,
    };
    let params = Parameters::new(&literal, AllowInsecure::YesForTestsOnly).unwrap();
    let mut kg = KeyGenerator::new(&params).unwrap();
    let keys = kg.evaluation_keys(&[], false);
    let encoder = Encoder::new(&params);
    let mut decryptor = Decryptor::new(kg.into_secret_key()).unwrap();
    let eval = Evaluator::new(&params, keys).unwrap();
    let slots = params.slots();
    let level = params.max_level();
    let scale = 2f64.powi(45);
    let (mut fused_sum, mut unfused_sum) = (0.0, 0.0);
    let pairs = 8;
    for pair in 0..pairs {
        let (a, b) = (values(slots, 100 + pair), values(slots, 200 + pair));
        let mut enc = |v: &[Complex64]| {
            decryptor
                .encrypt_symmetric(&encoder.encode_complex(v, slots, level, scale).unwrap())
                .unwrap()
        };
        let (ca, cb) = (enc(&a), enc(&b));
        let prod: Vec<_> = a.iter().zip(&b).map(|(x, y)| x * y).collect();
        let dec = |c: &Ciphertext| {
            encoder
                .decode_complex(&decryptor.decrypt(c).unwrap())
                .unwrap()
        };
        let unfused = bits(
            &dec(&eval.rescale(&eval.mul(&ca, &cb).unwrap()).unwrap()),
            &prod,
        );
        let fused = bits(&dec(&eval.mul_relin_rescale(&ca, &cb).unwrap()), &prod);
        fused_sum += fused;
        unfused_sum += unfused;
    }
    let (fused, unfused) = (fused_sum / pairs as f64, unfused_sum / pairs as f64);
    eprintln!(
        "60-bit primes, mean bits over {pairs} pairs: fused {fused:.2}, unfused {unfused:.2}"
    );
    assert!(
        fused > unfused - 0.3,
        "fused {fused:.2} bits, unfused {unfused:.2}"
    );
    // The maximum over 1024 slots sits ~3.7 standard deviations out: ~19 bits measured; ask for 17.
    assert!(fused > 17.0, "fused {fused:.2} bits");
}

/// The element-wise ops, cut into chunks of limbs at low levels, give the limb-wise residues (u128
/// arithmetic as the reference), on one and two threads; the sequential hoisted rotations equal the
/// side-by-side ones. TEST_INSECURE_N12_L8 at level 1: 2-6 limbs, so the loops split every limb.
#[test]
fn chunked_ops_match_limb_wise_arithmetic() {
    let mut k = kit("TEST_INSECURE_N12_L8", &[1, 2, 5]);
    let a = k.encrypt(&values(k.params.slots(), 1));
    let b = k.encrypt(&values(k.params.slots(), 2));
    let (a, b) = (
        k.eval.drop_level(&a, 1).unwrap(),
        k.eval.drop_level(&b, 1).unwrap(),
    );
    let pt = k
        .encoder
        .encode_complex(&values(k.params.slots(), 3), k.params.slots(), 1, 1024.0)
        .unwrap();
    let ring = k.params.ring();
    let limb_wise =
        |x: &crate::ring::RnsPoly, f: &dyn Fn(u128, usize, usize) -> u128| -> Vec<u64> {
            (0..x.limbs())
                .flat_map(|i| {
                    let q = ring.modulus(x.q_len(), i).value() as u128;
                    (0..x.n()).map(move |j| (f(q, i, j) % q) as u64)
                })
                .collect()
        };
    let at = |p: &crate::ring::RnsPoly, i: usize, j: usize| p.limb(i)[j] as u128;
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let (a0, a1, b0, b1) = (&a.polys[0], &a.polys[1], &b.polys[0], &b.polys[1]);
            let sum = k.eval.add(&a, &b).unwrap();
            assert_eq!(
                sum.polys[1].data(),
                limb_wise(a1, &|_, i, j| at(a1, i, j) + at(b1, i, j))
            );
            let diff = k.eval.sub(&a, &b).unwrap();
            assert_eq!(
                diff.polys[0].data(),
                limb_wise(a0, &|q, i, j| at(a0, i, j) + q - at(b0, i, j))
            );
            let neg = k.eval.neg(&a).unwrap();
            assert_eq!(
                neg.polys[0].data(),
                limb_wise(a0, &|q, i, j| q - at(a0, i, j))
            );
            let prod = k.eval.mul_plain(&a, &pt).unwrap();
            assert_eq!(
                prod.polys[1].data(),
                limb_wise(a1, &|_, i, j| at(a1, i, j) * at(&pt.poly, i, j))
            );
            let t = k.eval.mul_no_relin(&a, &b).unwrap();
            assert_eq!(
                t.polys[1].data(),
                limb_wise(a0, &|q, i, j| {
                    at(a0, i, j) * at(b1, i, j) % q + at(a1, i, j) * at(b0, i, j) % q
                })
            );
            assert_eq!(
                t.polys[2].data(),
                limb_wise(a1, &|_, i, j| at(a1, i, j) * at(b1, i, j))
            );
            let mut acc = a.clone();
            k.eval.add_assign(&mut acc, &b).unwrap();
            assert_eq!(acc.polys, sum.polys);
            let hoisted = k.eval.rotate_hoisted(&a, &[1, 2, 5]).unwrap();
            let sequential = k.eval.rotate_hoisted_sequential(&a, &[1, 2, 5]).unwrap();
            for (h, s) in hoisted.iter().zip(&sequential) {
                assert_eq!(h.polys, s.polys);
            }
        });
    }
    // And the rotation is right: slot j of the result holds slot j + 2 of the input.
    let want = values(k.params.slots(), 1);
    let got = k.decrypt(&k.eval.rotate(&a, 2).unwrap());
    let shifted: Vec<Complex64> = (0..want.len())
        .map(|j| want[(j + 2) % want.len()])
        .collect();
    assert!(bits(&got, &shifted) > 18.0);
}

/// The double-hoisted linear combination sum_t rot_{k_t}(a) * pt_t against the f64 product, and against
/// the same sum from single rotations, plaintext products and additions, at N = 2^11 on 50-bit special
/// primes, at the top level and a lower one, with more terms than one batch and a repeated rotation.
#[test]
fn rotate_mul_plain_sum_matches_rotations_times_plaintexts() {
    let shifts: Vec<i64> = vec![0, 1, 3, -1, 2, 4, 8, 1, 3, -1];
    let mut k = kit("TEST_INSECURE_N11_L6", &[1, -1, 3, 2, 4, 8]);
    let slots = k.params.slots();
    let a = values(slots, 21);
    let diags: Vec<Vec<Complex64>> = (0..shifts.len())
        .map(|t| values(slots, 100 + t as u64))
        .collect();
    let want: Vec<Complex64> = (0..slots)
        .map(|j| {
            shifts
                .iter()
                .zip(&diags)
                .map(|(&r, d)| d[j] * a[(j as i64 + r).rem_euclid(slots as i64) as usize])
                .sum()
        })
        .collect();
    let scale = k.params.default_scale();
    for level in [k.params.max_level(), 2] {
        let ca = k.encrypt(&a);
        let ca = k.eval.drop_level(&ca, level).unwrap();
        let pts: Vec<Plaintext> = diags
            .iter()
            .map(|d| k.encoder.encode_extended(d, slots, level, scale).unwrap())
            .collect();
        let terms: Vec<(i64, &Plaintext)> = shifts.iter().copied().zip(&pts).collect();
        let got = k.eval.rotate_mul_plain_sum(&ca, &terms).unwrap();
        assert_eq!((got.level(), got.scale()), (level, ca.scale() * scale));
        // The reference: each rotation brought down on its own, times a Q_l plaintext.
        let mut reference: Option<Ciphertext> = None;
        for (&r, d) in shifts.iter().zip(&diags) {
            let pt = k.encoder.encode_complex(d, slots, level, scale).unwrap();
            let rotated = k.eval.rotate(&ca, r).unwrap();
            let term = k.eval.mul_plain(&rotated, &pt).unwrap();
            match reference.as_mut() {
                None => reference = Some(term),
                Some(s) => k.eval.add_assign(s, &term).unwrap(),
            }
        }
        let reference = reference.unwrap();
        let (got, reference) = (
            k.eval.rescale(&got).unwrap(),
            k.eval.rescale(&reference).unwrap(),
        );
        let (bits_got, bits_ref) = (
            bits(&k.decrypt(&got), &want),
            bits(&k.decrypt(&reference), &want),
        );
        // 10 terms of |d| <= 1 on fresh public-key noise ~2^-25 each (module docs): ~2^-21 in the worst
        // slot, 18 bits with margin; a wrong rotation, key or P limb gives errors of order 1. Double
        // hoisting only drops the per-rotation ModDown roundings, so it may not be worse than the
        // reference by more than the spread of one decryption (0.5 bits).
        assert!(
            bits_got > 18.0 && bits_got > bits_ref - 0.5,
            "level {level}: {bits_got:.2} bits, single rotations {bits_ref:.2}"
        );
    }
    // Plaintexts over Q_l only are refused with a clear error.
    let ca = k.encrypt(&a);
    let pt = k
        .encoder
        .encode_complex(&diags[0], slots, ca.level(), scale)
        .unwrap();
    assert!(matches!(
        k.eval.rotate_mul_plain_sum(&ca, &[(1, &pt)]),
        Err(RuntimeError::Internal { .. })
    ));
}
