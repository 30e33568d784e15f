//! The BSGS linear-transform engine on ciphertexts against the plain matrix-vector product.

#![allow(clippy::unwrap_used)] // tests may unwrap

use fhec_ir::ckks_params::AllowInsecure;
use fhec_runtime::bootstrap::{precision_bits, GiantSteps, LinearTransform};
use fhec_runtime::ckks::{Decryptor, Encoder, Encryptor, Evaluator, KeyGenerator, Parameters};
use num_complex::Complex64;

fn pseudo_random(len: usize, seed: u64) -> Vec<Complex64> {
    let mut s = seed;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    };
    (0..len).map(|_| Complex64::new(next(), next())).collect()
}

#[test]
fn bsgs_transform_matches_the_plain_product() {
    let params =
        Parameters::preset("TEST_INSECURE_N10_L4", AllowInsecure::YesForTestsOnly).unwrap();
    let encoder = Encoder::new(&params);
    for slots in [params.max_slots(), 32] {
        let offsets = [0i64, 1, 3, 7, 12, -5, (slots / 2) as i64];
        let diags = offsets.iter().enumerate().map(|(i, &k)| {
            (
                k,
                pseudo_random(slots, 10 + i as u64)
                    .iter()
                    .map(|x| x * 0.3)
                    .collect(),
            )
        });
        let t = LinearTransform::from_diagonals(slots, diags).unwrap();
        let plan = t.bsgs_plan();
        assert!(plan.rotation_count() < offsets.len());
        let mut keygen = KeyGenerator::new(&params).unwrap();
        let pk = keygen.public_key();
        let keys = keygen.evaluation_keys(&plan.rotations(), false);
        let eval = Evaluator::new(&params, keys).unwrap();
        let mut enc = Encryptor::new(&params, pk).unwrap();
        let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
        let x = pseudo_random(slots, 5);
        let level = params.max_level();
        let ct = enc
            .encrypt(
                &encoder
                    .encode_complex(&x, slots, level, params.default_scale())
                    .unwrap(),
            )
            .unwrap();
        let target = params.default_scale();
        let out = plan.apply(&eval, &encoder, &ct, target).unwrap();
        assert_eq!(out.level(), level - 1);
        assert_eq!(out.scale(), target);
        let got = encoder.decode_complex(&dec.decrypt(&out).unwrap()).unwrap();
        let bits = precision_bits(&got, &t.apply_plain(&x));
        // Scale 2^40 with fresh noise ~2^-27 per slot and 7 terms: 20 bits leaves margin; a wrong rotation or
        // diagonal gives errors of order 1 (0 bits).
        assert!(bits > 20.0, "slots {slots}: {bits:.1} bits");
    }
}

/// Both giant-step schemes (direct giant rotations, and Horner's scheme with only rot_{±g}) at several
/// giant steps give the plain product, and the Horner plans need at most the two giant keys.
#[test]
fn horner_and_direct_giant_steps_match_the_plain_product() {
    let params =
        Parameters::preset("TEST_INSECURE_N10_L4", AllowInsecure::YesForTestsOnly).unwrap();
    let encoder = Encoder::new(&params);
    let slots = 64;
    // A DFT-like band of offsets -9..9 plus a far one, so that both signs of giant indices occur.
    let offsets: Vec<i64> = (-9i64..=9).chain([30]).collect();
    let diags = offsets.iter().enumerate().map(|(i, &k)| {
        (
            k,
            pseudo_random(slots, 40 + i as u64)
                .iter()
                .map(|x| x * 0.1)
                .collect(),
        )
    });
    let t = LinearTransform::from_diagonals(slots, diags).unwrap();
    let plans: Vec<_> = [2usize, 4, 8]
        .iter()
        .flat_map(|&g| {
            [GiantSteps::Direct, GiantSteps::Horner]
                .into_iter()
                .map(move |s| (g, s))
        })
        .map(|(g, s)| t.bsgs_plan_with(g, s))
        .collect();
    let mut rotations: Vec<i64> = plans.iter().flat_map(|p| p.rotations()).collect();
    rotations.sort_unstable();
    rotations.dedup();
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let eval = Evaluator::new(&params, keygen.evaluation_keys(&rotations, false)).unwrap();
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
    let x = pseudo_random(slots, 7);
    let level = params.max_level();
    let ct = enc
        .encrypt(
            &encoder
                .encode_complex(&x, slots, level, params.default_scale())
                .unwrap(),
        )
        .unwrap();
    let want = t.apply_plain(&x);
    for plan in &plans {
        if plan.scheme() == GiantSteps::Horner {
            assert!(
                plan.giant_rotations().len() <= 2,
                "{:?}",
                plan.giant_rotations()
            );
        }
        let out = plan
            .apply(&eval, &encoder, &ct, params.default_scale())
            .unwrap();
        let got = encoder.decode_complex(&dec.decrypt(&out).unwrap()).unwrap();
        let bits = precision_bits(&got, &want);
        // As above: 20 terms of fresh noise ~2^-27 leave 20 bits with margin; any misplaced diagonal or
        // rotation gives an error of order 0.1 per slot (about 3 bits).
        assert!(
            bits > 20.0,
            "g {} {:?}: {bits:.1} bits",
            plan.giant_step(),
            plan.scheme()
        );
    }
}

/// Double hoisting (`apply`: babies, products and giant steps in Q_l P, one ModDown + rescale at the end)
/// against single hoisting (`apply_single_hoisted`: one ModDown per rotation) on the same ciphertext, at
/// N = 2^11 (the bootstrap test chain: 60-bit special primes, the split kernel on the P limbs) and 2^12
/// (50-bit ones, IFMA), through both product paths (by limb from subring coefficients, with short-period
/// diagonals on the direct subring transform, and whole plaintexts over Q_l P) and both giant schemes.
#[test]
fn double_hoisting_matches_single_hoisting() {
    let boot = fhec_runtime::bootstrap::BootstrapPreset::named("TEST_INSECURE_BOOT_N11").unwrap();
    let sets = [
        Parameters::new(&boot.literal, AllowInsecure::YesForTestsOnly).unwrap(),
        Parameters::preset("TEST_INSECURE_N12_L8", AllowInsecure::YesForTestsOnly).unwrap(),
    ];
    for params in sets {
        let encoder = Encoder::new(&params);
        let slots = params.max_slots();
        // A band of offsets -6..6 and a far one; every third diagonal has period 4 (the subring path).
        let offsets: Vec<i64> = (-6i64..=6).chain([(slots / 4) as i64]).collect();
        let diags = offsets.iter().enumerate().map(|(i, &k)| {
            let d = pseudo_random(slots, 70 + i as u64);
            let d: Vec<Complex64> = if i % 3 == 0 {
                (0..slots).map(|s| d[s % 4] * 0.3).collect()
            } else {
                d.iter().map(|x| x * 0.3).collect()
            };
            (k, d)
        });
        let t = LinearTransform::from_diagonals(slots, diags).unwrap();
        let mut plans = Vec::new();
        for scheme in [GiantSteps::Direct, GiantSteps::Horner] {
            let plan = t.bsgs_plan_with(4, scheme);
            plans.push(plan.clone().with_slot_coefficients(&encoder).unwrap());
            plans.push(plan);
        }
        let mut rotations: Vec<i64> = plans.iter().flat_map(|p| p.rotations()).collect();
        rotations.sort_unstable();
        rotations.dedup();
        let mut keygen = KeyGenerator::new(&params).unwrap();
        let pk = keygen.public_key();
        let eval = Evaluator::new(&params, keygen.evaluation_keys(&rotations, false)).unwrap();
        let mut enc = Encryptor::new(&params, pk).unwrap();
        let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
        let x = pseudo_random(slots, 9);
        let want = t.apply_plain(&x);
        for level in [params.max_level(), 2] {
            let ct = enc
                .encrypt(
                    &encoder
                        .encode_complex(&x, slots, level, params.default_scale())
                        .unwrap(),
                )
                .unwrap();
            for plan in &plans {
                let target = params.default_scale();
                let double = plan.apply(&eval, &encoder, &ct, target).unwrap();
                let single = plan
                    .apply_single_hoisted(&eval, &encoder, &ct, target)
                    .unwrap();
                assert_eq!((double.level(), double.scale()), (level - 1, target));
                let decode = |c| encoder.decode_complex(&dec.decrypt(c).unwrap()).unwrap();
                let (got, reference) = (decode(&double), decode(&single));
                // The two differ by rounding only: single hoisting leaves each baby rotation its
                // ModDown's rounding e (uniform in [-1/2, 1/2] per coefficient of e_0 + e_1 s) times the
                // diagonal, whose slot values have std sqrt(N (1 + h) / 12) <= 2^10 at N = 2^12 (any
                // secret weight h <= N), times |d| <= 0.3 over <= 14 terms, over the scale 2^40:
                // ~2^-30 per slot. Double hoisting's one rounding at the end is not multiplied by a
                // diagonal. 2^-22 leaves a factor 2^8; a wrong rotation, key, limb or diagonal gives
                // errors of order 0.1 (2^-3).
                let worst = got
                    .iter()
                    .zip(&reference)
                    .map(|(a, b)| (a - b).norm())
                    .fold(0.0, f64::max);
                let what = format!(
                    "N 2^{}, level {level}, g {} {:?}",
                    params.n().trailing_zeros(),
                    plan.giant_step(),
                    plan.scheme()
                );
                assert!(worst < 2f64.powi(-22), "{what}: max difference {worst:e}");
                // And against the plain product, double hoisting loses nothing (fresh noise ~2^-27 per
                // slot bounds both at ~20 bits; 0.5 bits covers the spread of one decryption).
                let (bits, bits_single) = (
                    precision_bits(&got, &want),
                    precision_bits(&reference, &want),
                );
                assert!(
                    bits > 20.0 && bits > bits_single - 0.5,
                    "{what}: {bits:.2} bits (single hoisting {bits_single:.2})"
                );
            }
        }
    }
}
