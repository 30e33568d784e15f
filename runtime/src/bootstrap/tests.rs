//! Bootstrapping unit tests at N = 2^11 that need crate internals or compare two circuit variants on the
//! same keys: the real-slot mode (one EvalMod) against the complex one (two), and the diagonal encoding
//! from precomputed coefficients against the encoder.

#![allow(clippy::unwrap_used)] // tests may unwrap

use num_complex::Complex64;

use crate::bootstrap::params::TEST_INSECURE_BOOT_N11;
use crate::bootstrap::{
    generate_keys, precision_bits, BootstrapCircuit, BootstrapPreset, Bootstrapper,
};
use crate::ckks::{Decryptor, Encoder, Encryptor, KeyGenerator, Parameters};
use crate::ring::Form;
use fhec_ir::ckks_params::AllowInsecure;

fn sweep(slots: usize, imaginary: f64) -> Vec<Complex64> {
    (0..slots)
        .map(|i| {
            let t = -1.0 + 2.0 * i as f64 / (slots - 1) as f64;
            Complex64::new(t, imaginary * (1.0 - t * t))
        })
        .collect()
}

fn mean_abs(v: impl Iterator<Item = f64>) -> f64 {
    let (sum, count) = v.fold((0.0, 0usize), |(s, c), x| (s + x.abs(), c + 1));
    sum / count.max(1) as f64
}

/// Real-slot bootstrapping (EvalMod once) refreshes real values as precisely as the complex circuit (EvalMod
/// on both halves), and on complex input it keeps exactly the real parts (the level-0 projection), while
/// the complex circuit keeps both. Same keys, same ciphertexts. The bars: 20 bits is the target;
/// real mode must not be more than 1 bit behind the complex circuit on real values (measured: 27.1
/// against 26.4 bits; without the projection, complex input gave 3 bits, i.e. a wrong reconstruction
/// fails this by far).
#[test]
fn real_slot_bootstrap_matches_the_complex_circuit() {
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11).unwrap();
    assert!(
        preset.boot.real_slots,
        "the presets run the real-slot circuit"
    );
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let real_circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
    let mut complex_boot = preset.boot.clone();
    complex_boot.real_slots = false;
    let complex_circuit = BootstrapCircuit::new(&params, &complex_boot).unwrap();
    assert_eq!(real_circuit.rotations(), complex_circuit.rotations());
    assert_eq!(real_circuit.depth(), complex_circuit.depth());
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let keys = generate_keys(&real_circuit, &mut keygen, &[], false).unwrap();
    let real = Bootstrapper::new(real_circuit, keys.clone()).unwrap();
    let complex = Bootstrapper::new(complex_circuit, keys).unwrap();
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
    let slots = 1usize << preset.boot.log_slots;
    let mut run = |boot: &Bootstrapper, x: &[Complex64]| {
        let pt = encoder
            .encode_complex(x, slots, 0, params.default_scale())
            .unwrap();
        let ct = enc.encrypt(&pt).unwrap();
        let out = boot.bootstrap(&ct).unwrap();
        assert_eq!(out.level(), preset.compute_levels);
        encoder.decode_complex(&dec.decrypt(&out).unwrap()).unwrap()
    };
    let x = sweep(slots, 0.0);
    let got_real = run(&real, &x);
    let got_complex = run(&complex, &x);
    let bits_real = precision_bits(&got_real, &x);
    let bits_complex = precision_bits(&got_complex, &x);
    let im_real = mean_abs(got_real.iter().map(|c| c.im));
    eprintln!(
        "real values: real-slot circuit {bits_real:.2} bits (mean |imag| 2^{:.1}), complex circuit \
         {bits_complex:.2} bits",
        im_real.log2()
    );
    assert!(bits_real >= 20.0 && bits_complex >= 20.0);
    assert!(bits_real > bits_complex - 1.0);
    // A refreshed real ciphertext is real up to rounding (y + conj(y) is exactly self-conjugate).
    assert!(
        im_real < 2f64.powi(-30),
        "imaginary parts 2^{}",
        im_real.log2()
    );

    let z = sweep(slots, 0.5);
    let got_real = run(&real, &z);
    let got_complex = run(&complex, &z);
    let re: Vec<Complex64> = z.iter().map(|c| Complex64::new(c.re, 0.0)).collect();
    let bits_re = precision_bits(&got_real, &re);
    let bits_z = precision_bits(&got_complex, &z);
    eprintln!("complex values: real-slot circuit vs real parts {bits_re:.2} bits, complex circuit {bits_z:.2} bits");
    assert!(bits_re >= 20.0, "real parts {bits_re:.2} bits");
    assert!(bits_z >= 20.0, "complex circuit {bits_z:.2} bits");
}

/// Encoding from precomputed subring coefficients gives exactly the encoder's plaintext over Q_l, and over
/// Q_l P the P limbs are the same integers reduced modulo P (the reference: `from_signed` of the rounded
/// coefficients, an independent path).
#[test]
fn coefficient_encoding_matches_the_encoder() {
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let encoder = Encoder::new(&params);
    let ring = params.ring();
    let n = params.n();
    for slots in [params.max_slots(), 16] {
        let values = sweep(slots, 0.7);
        let coeffs = encoder.slot_coefficients(&values, slots).unwrap();
        // 2^66 takes the i128 path (as CoeffsToSlots' first diagonals do), 2^140 the f64 one.
        for (level, scale) in [
            (params.max_level(), 2f64.powi(60)),
            (3, 2f64.powi(40)),
            (params.max_level(), 2f64.powi(66)),
            (5, 2f64.powi(140)),
        ] {
            let want = encoder
                .encode_complex(&values, slots, level, scale)
                .unwrap();
            let got = encoder
                .encode_slot_coefficients(&coeffs, level, scale, false)
                .unwrap();
            assert_eq!(got, want.poly, "slots {slots}, level {level}");
            if scale > 2f64.powi(62) {
                continue;
            }
            let qp = encoder
                .encode_slot_coefficients(&coeffs, level, scale, true)
                .unwrap();
            let gap = n / 2 / slots;
            let mut ints = vec![0i64; n];
            for (i, c) in coeffs.iter().enumerate() {
                ints[i * gap] = (c.re * scale).round() as i64;
                ints[i * gap + n / 2] = (c.im * scale).round() as i64;
            }
            let mut reference = ring.from_signed(&ints, level + 1, params.p().len());
            ring.to_ntt(&mut reference);
            assert_eq!(qp.form(), Form::Ntt);
            assert_eq!(qp, reference, "slots {slots}, level {level}, over Q_l P");
        }
    }
}

/// In plain f64 arithmetic, SlotsToCoeffs on the real half of the bit-reversed coefficients with the
/// constant coefficient halved, followed by y + conj(y), gives back real slot values exactly (up to f64
/// rounding): the real-slot circuit loses nothing by dropping the imaginary half.
#[test]
fn real_half_reconstruction_is_exact_in_plain_arithmetic() {
    use crate::bootstrap::dft::{bit_reversed, halve_constant_coefficient, slots_to_coeffs};
    use crate::bootstrap::SlotLayout;
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let encoder = Encoder::new(&params);
    let slots = params.max_slots();
    let layout = SlotLayout {
        slots,
        n_ring: params.n(),
    };
    let x: Vec<Complex64> = (0..slots)
        .map(|i| Complex64::new(((i * 7919) % 1000) as f64 / 500.0 - 1.0, 0.0))
        .collect();
    let w = bit_reversed(&encoder.slot_coefficients(&x, slots).unwrap());
    let mut v: Vec<Complex64> = w.iter().map(|c| Complex64::new(c.re, 0.0)).collect();
    let mut maps = slots_to_coeffs(layout, 3, 1.0);
    maps[0] = maps[0].after(&halve_constant_coefficient(layout));
    for m in &maps {
        v = m.apply_plain(&v);
    }
    let worst = v
        .iter()
        .zip(&x)
        .map(|(y, want)| (y + y.conj() - want).norm())
        .fold(0.0, f64::max);
    assert!(worst < 1e-9, "worst error {worst:e}");
}

/// The direct NTT-form evaluation of subring plaintexts equals the encoder's NTT path exactly, for every
/// period from 1 slot to the full slot count (t = 2 to N coefficients) and at several levels; coefficients
/// beyond i64 are declined (the caller then takes the NTT path).
#[test]
fn subring_evaluation_matches_the_ntt() {
    use crate::bootstrap::subring::{SubringNtt, MAX_TERMS};
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let encoder = Encoder::new(&params);
    let sub = SubringNtt::new(&params).unwrap();
    let mut p = 1;
    while 2 * p <= MAX_TERMS && p <= params.max_slots() {
        let values = sweep(p.max(2), 0.6)[..p].to_vec();
        let coeffs = encoder.slot_coefficients(&values, p).unwrap();
        for (level, scale) in [(params.max_level(), 2f64.powi(60)), (2, 2f64.powi(40))] {
            let want = encoder
                .encode_slot_coefficients(&coeffs, level, scale, false)
                .unwrap();
            let got = sub.encode(&coeffs, level, scale).unwrap().unwrap();
            assert_eq!(got, want, "period {p}, level {level}");
        }
        p <<= 1;
    }
    let coeffs = encoder.slot_coefficients(&sweep(32, 0.1), 32).unwrap();
    assert!(sub.encode(&coeffs, 3, 2f64.powi(70)).unwrap().is_none());
}

/// The vector and the scalar BSGS multiply-accumulate agree exactly, at a level whose chain mixes primes
/// below 2^51 (IFMA) and 60-bit ones (the 30-bit split AVX-512 kernel up to 8 terms), for 1 to 9 terms.
#[test]
fn simd_and_scalar_multiply_accumulate_agree() {
    use crate::bootstrap::lintrans::multiply_accumulate_with;
    use crate::ckks::Evaluator;
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let level = 8;
    assert!(params.q()[..=level].iter().any(|&q| q < 1 << 51));
    assert!(params.q()[..=level].iter().any(|&q| q >= 1 << 51));
    let encoder = Encoder::new(&params);
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let eval = Evaluator::new(&params, keygen.evaluation_keys(&[], false)).unwrap();
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let slots = params.max_slots();
    let cts: Vec<_> = (0..9)
        .map(|i| {
            let pt = encoder
                .encode_complex(&sweep(slots, 0.1 * i as f64), slots, level, 2f64.powi(40))
                .unwrap();
            enc.encrypt(&pt).unwrap()
        })
        .collect();
    let terms: Vec<_> = cts
        .iter()
        .enumerate()
        .map(|(i, ct)| {
            let d = sweep(slots, 0.3 - 0.05 * i as f64);
            (
                ct,
                encoder
                    .encode_complex(&d, slots, level, 2f64.powi(50))
                    .unwrap(),
            )
        })
        .collect();
    // 8 terms take the vector kernels (IFMA below 2^51, the 30-bit split one at the 60-bit limbs), 9 the
    // split kernel's limit plus one (the u128 loop at the 60-bit limbs).
    for count in [1, 5, 8, 9] {
        let simd = multiply_accumulate_with(&eval, &terms[..count], true).unwrap();
        let scalar = multiply_accumulate_with(&eval, &terms[..count], false).unwrap();
        assert_eq!(simd.polys, scalar.polys, "{count} terms");
    }
}

/// The circuit runs independent operations side by side (the two Horner chains and the encodings of a
/// transform, the Chebyshev powers of equal depth and the halves of each split in EvalMod); every part is
/// computed by the same operations whatever the schedule and the parts are summed mod q, which is exact.
/// So a bootstrap on 2 or 3 threads must equal the one on a single thread (sequential execution) bit for
/// bit, for full and sparse packing.
#[test]
fn bootstrap_is_bit_identical_on_one_two_and_three_threads() {
    for name in [
        TEST_INSECURE_BOOT_N11,
        crate::bootstrap::params::TEST_INSECURE_BOOT_N11_SPARSE,
    ] {
        let preset = BootstrapPreset::named(name).unwrap();
        let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
        let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
        let mut keygen = KeyGenerator::new(&params).unwrap();
        let pk = keygen.public_key();
        let keys = generate_keys(&circuit, &mut keygen, &[], false).unwrap();
        let boot = Bootstrapper::new(circuit, keys).unwrap();
        let encoder = Encoder::new(&params);
        let mut enc = Encryptor::new(&params, pk).unwrap();
        let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
        let slots = 1usize << preset.boot.log_slots;
        let x = sweep(slots, 0.0);
        let pt = encoder
            .encode_complex(&x, slots, 0, params.default_scale())
            .unwrap();
        let ct = enc.encrypt(&pt).unwrap();
        let on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| boot.bootstrap(&ct).unwrap())
        };
        let serial = on(1);
        for threads in [2, 3] {
            let parallel = on(threads);
            assert_eq!(parallel.level, serial.level, "{name}, {threads} threads");
            assert_eq!(parallel.scale, serial.scale, "{name}, {threads} threads");
            assert!(
                parallel.polys == serial.polys,
                "{name}: {threads} threads differ from one"
            );
        }
        // And the result is still a bootstrap (the bar of bootstrap_refresh.rs).
        let got = encoder
            .decode_complex(&dec.decrypt(&serial).unwrap())
            .unwrap();
        let bits = precision_bits(&got, &x);
        eprintln!("{name}: {bits:.2} bits, identical on 1, 2 and 3 threads");
        assert!(bits >= 20.0, "{name}: {bits:.2} bits");
    }
}

/// Each giant group's products computed limb by limb (the plaintext limbs encoded into a per-thread
/// scratch and consumed at once) equal the whole-plaintext path bit for bit, for every CoeffsToSlots and
/// SlotsToCoeffs plan of full and sparse packing (subring and NTT-encoded diagonals, IFMA and u128 limbs),
/// on 1 and 2 threads; and the by-limb path really runs for all their diagonals.
#[test]
fn by_limb_products_equal_whole_plaintexts() {
    for name in [
        TEST_INSECURE_BOOT_N11,
        crate::bootstrap::params::TEST_INSECURE_BOOT_N11_SPARSE,
    ] {
        let preset = BootstrapPreset::named(name).unwrap();
        let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
        let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
        let mut keygen = KeyGenerator::new(&params).unwrap();
        let pk = keygen.public_key();
        let keys = generate_keys(&circuit, &mut keygen, &[], false).unwrap();
        let boot = Bootstrapper::new(circuit, keys).unwrap();
        let encoder = Encoder::new(&params);
        let mut enc = Encryptor::new(&params, pk).unwrap();
        let view = boot.circuit().layout().view();
        // S2C at a level of 40-bit primes (IFMA limbs) and C2S at the top (60-bit primes, u128 limbs).
        let s2c_level = boot.circuit().output_level() + 1;
        let plans = boot
            .circuit()
            .c2s
            .iter()
            .map(|p| (p, params.max_level()))
            .chain(boot.circuit().s2c.iter().map(|p| (p, s2c_level)));
        for (index, (plan, level)) in plans.enumerate() {
            // The circuit's scales: input at about q_level, output at q_{level-1}, diagonals at ~q_{level-1}.
            let scale = params.q()[level] as f64;
            let pt = encoder
                .encode_complex(&sweep(view, 0.2), view, level, scale)
                .unwrap();
            let mut ct = enc.encrypt(&pt).unwrap();
            ct.slots = view;
            let target = params.q()[level - 1] as f64;
            let pt_scale = target * params.q()[level] as f64 / scale;
            assert!(
                plan.by_limb_covers(&encoder, level, pt_scale).unwrap(),
                "{name}, plan {index}: the by-limb path must run"
            );
            let on = |threads: usize, by_limb: bool| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap()
                    .install(|| {
                        plan.apply_before_rescale_with(
                            boot.evaluator(),
                            &encoder,
                            &ct,
                            target,
                            by_limb,
                        )
                        .unwrap()
                    })
            };
            let whole = on(1, false);
            for threads in [1, 2] {
                let by_limb = on(threads, true);
                assert_eq!(by_limb.scale, whole.scale, "{name}, plan {index}");
                assert!(
                    by_limb.polys == whole.polys,
                    "{name}, plan {index}, {threads} threads: by-limb products differ"
                );
            }
        }
    }
}

/// EvalMod's baby polynomials (`evalmod::linear_combination`: one pass over the output limbs) equal the
/// evaluator's path bit for bit (a level drop, `mul_const_with_scale` per term, the additions in order and
/// `add_const_assign` at the last term's scale), and decrypt to sum c_i T_i(x) by Clenshaw's recurrence
/// in f64. The powers T_1..T_7 come from EvalMod's own `Powers` at TEST_INSECURE_BOOT_N11_SINE's
/// EvalMod input level, so they sit at three different levels. Tolerance of the decrypted check: 1e-6
/// against values of size ~1 (the encryption and products' noise at scale 2^60 over 2^11 is ~2^-30;
/// a wrong constant or a missing term is off by ~1e-2 or more).
#[test]
fn baby_polynomial_combination_matches_the_evaluator() {
    use crate::bootstrap::evalmod::{chebyshev_eval, linear_combination, Powers};
    use crate::bootstrap::params::TEST_INSECURE_BOOT_N11_SINE;
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11_SINE).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let keys = generate_keys(&circuit, &mut keygen, &[], false).unwrap();
    let boot = Bootstrapper::new(circuit, keys).unwrap();
    let eval = boot.evaluator();
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
    let slots = 1usize << preset.boot.log_slots;
    let x: Vec<Complex64> = sweep(slots, 0.0).iter().map(|v| v * 0.9).collect();
    let top = params.max_level() - preset.boot.c2s_levels;
    let scale = params.q()[top] as f64;
    let ct = enc
        .encrypt(&encoder.encode_complex(&x, slots, top, scale).unwrap())
        .unwrap();
    let powers = Powers::compute(eval, &ct, 1..8, false).unwrap();
    let levels: Vec<usize> = (1..8).map(|i| powers.get(i).unwrap().level).collect();
    assert!(levels.iter().min() < levels.iter().max(), "{levels:?}");
    let level = *levels.iter().min().unwrap();
    // A baby polynomial of the sine EvalMod (its first 8 Chebyshev coefficients) and one with a zero term.
    let sine = boot.circuit().evalmod().coeffs[..8].to_vec();
    let mixed = vec![0.25, -0.5, 0.0, 0.125, 1.0, -0.75, 0.3, 0.01];
    for coeffs in [sine, mixed] {
        let pre_scale = params.q()[level] as f64 * 2f64.powi(40);
        let got = linear_combination(eval, &powers, &coeffs, level, pre_scale).unwrap();
        let mut want: Option<crate::ckks::Ciphertext> = None;
        for (i, &c) in coeffs.iter().enumerate().skip(1) {
            let t = eval.drop_level(powers.get(i).unwrap(), level).unwrap();
            let term = eval
                .mul_const_with_scale(&t, Complex64::new(c, 0.0), pre_scale / t.scale)
                .unwrap();
            match want.as_mut() {
                None => want = Some(term),
                Some(w) => {
                    eval.set_scale(w, term.scale).unwrap();
                    eval.add_assign(w, &term).unwrap();
                }
            }
        }
        let mut want = want.unwrap();
        eval.add_const_assign(&mut want, Complex64::new(coeffs[0], 0.0))
            .unwrap();
        assert_eq!((got.level, got.scale), (want.level, want.scale));
        for (g, w) in got.polys.iter().zip(&want.polys) {
            assert!(
                g.data() == w.data(),
                "the combination differs from the evaluator's path"
            );
        }
        let mut rescaled = eval.rescale(&got).unwrap();
        eval.set_scale(&mut rescaled, 2f64.powi(40)).unwrap();
        let out = encoder
            .decode_complex(&dec.decrypt(&rescaled).unwrap())
            .unwrap();
        let worst = out
            .iter()
            .zip(&x)
            .map(|(o, xi)| (o.re - chebyshev_eval(&coeffs, xi.re)).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "decrypted combination off by {worst:e}");
    }
}

/// The sparse packing's trace in the extended basis (`trace_extended`: one ModDown per rotation and
/// one at the end) decrypts to the plain trace sum_j rot_(n j)(v) (n = 2^5 slots, gap 32 at N = 2^11,
/// 5 chained rotations at the top level), as the rotation chain with the evaluator's `rotate` does, and
/// the two agree to within their noise. Tolerance 2^-16: the trace sums the fresh encryption noise of
/// 32 slots (worst ~2^-24 each at scale 2^40 over 2^11, so at most 2^-19 summed; measured 2^-19.3 to
/// 2^-21 for both paths, key-switch noise far below); a missing or wrong rotation is off by ~1.
#[test]
fn extended_basis_trace_matches_the_rotation_chain() {
    use crate::bootstrap::params::TEST_INSECURE_BOOT_N11_SPARSE;
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11_SPARSE).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
    let rotations = circuit.trace_rotations();
    assert_eq!(rotations.len(), 5);
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let keys = generate_keys(&circuit, &mut keygen, &[], false).unwrap();
    let boot = Bootstrapper::new(circuit, keys).unwrap();
    let eval = boot.evaluator();
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
    let full = params.max_slots();
    let v: Vec<Complex64> = (0..full)
        .map(|i| Complex64::new(((i * 37 % 101) as f64 / 50.0) - 1.0, 0.0))
        .collect();
    let top = params.max_level();
    let ct = enc
        .encrypt(
            &encoder
                .encode_complex(&v, full, top, 2f64.powi(40))
                .unwrap(),
        )
        .unwrap();
    let got = crate::bootstrap::trace_extended(eval, &rotations, ct.clone()).unwrap();
    assert_eq!((got.level, got.scale), (ct.level, ct.scale));
    let mut chain = ct;
    for &k in &rotations {
        let r = eval.rotate(&chain, k).unwrap();
        eval.add_assign(&mut chain, &r).unwrap();
    }
    let n = 1usize << preset.boot.log_slots;
    let gap = full / n;
    let want: Vec<f64> = (0..full)
        .map(|s| (0..gap).map(|j| v[(s + n * j) % full].re).sum())
        .collect();
    let decode = |c: &crate::ckks::Ciphertext| {
        encoder
            .decode_complex(&dec.decrypt(c).unwrap())
            .unwrap()
            .iter()
            .map(|z| z.re)
            .collect::<Vec<f64>>()
    };
    let (got, chain) = (decode(&got), decode(&chain));
    let worst = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    };
    eprintln!(
        "trace: extended {:e}, chain {:e}, between {:e}",
        worst(&got, &want),
        worst(&chain, &want),
        worst(&got, &chain)
    );
    let bound = 2f64.powi(-16);
    assert!(
        worst(&got, &want) < bound,
        "trace off by {:e}",
        worst(&got, &want)
    );
    assert!(worst(&chain, &want) < bound);
    assert!(worst(&got, &chain) < bound);
}

/// EvalMod on a ciphertext (powers, the remainder chains' tensors summed and relinearised once, the
/// double angles) against its f64 evaluation `eval_plain`, at TEST_INSECURE_BOOT_N11_SINE's EvalMod
/// input level: u = t / (q_0 K) for integers I in -15..15 plus m in [-1, 1] scaled by Delta / (q_0 K).
/// Tolerance 2^-30 on outputs of size <= 1: the encryption noise at scale q_l ~2^60 is ~2^-50, the
/// products' roundings ~2^-45 amplified by up to 4^2 by the double angles; a wrong chain term (a
/// coefficient of 2^-20 or more lost) fails it.
#[test]
fn evalmod_on_ciphertexts_matches_its_plain_evaluation() {
    use crate::bootstrap::params::TEST_INSECURE_BOOT_N11_SINE;
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11_SINE).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let keys = generate_keys(&circuit, &mut keygen, &[], false).unwrap();
    let boot = Bootstrapper::new(circuit, keys).unwrap();
    let eval = boot.evaluator();
    let evalmod = boot.circuit().evalmod();
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
    let slots = 1usize << preset.boot.log_slots;
    let k = evalmod.k;
    let ratio = params.default_scale() / params.q()[0] as f64;
    let u: Vec<Complex64> = (0..slots)
        .map(|i| {
            let big = (i % 31) as f64 - 15.0;
            let m = -1.0 + 2.0 * (i % 97) as f64 / 96.0;
            Complex64::new((big + m * ratio) / k, 0.0)
        })
        .collect();
    let top = params.max_level() - preset.boot.c2s_levels;
    let ct = enc
        .encrypt(
            &encoder
                .encode_complex(&u, slots, top, params.q()[top] as f64)
                .unwrap(),
        )
        .unwrap();
    let out = evalmod.eval(eval, &ct).unwrap();
    assert_eq!(out.level, top - evalmod.depth());
    let got = encoder.decode_complex(&dec.decrypt(&out).unwrap()).unwrap();
    let worst = got
        .iter()
        .zip(&u)
        .map(|(g, x)| (g.re - evalmod.eval_plain(x.re)).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 2f64.powi(-30),
        "EvalMod off by 2^{:.1}",
        worst.log2()
    );
}

/// EvalMod with its doublings relabelled (input at 2 q_l, as the bootstrap delivers it) against the
/// integer-doubling path (input at q_l) on the same messages: both decrypt to the f64 `eval_plain`
/// within 2^-30 (the tolerance of `evalmod_on_ciphertexts_matches_its_plain_evaluation`, same noise
/// budget: the relabelled path's integers are the same size), at the same level, and the relabelled
/// output's scale is exactly twice the other's up to f64 rounding (1e-9 relative). A relabelling taken
/// at q_l, or a multiplication at 2 q_l, would square the scale's deviation at every power (2^-31 or
/// 2^31 off at T_32), which the scale check and the tolerance both catch.
#[test]
fn evalmod_relabelled_doublings_match_the_multiplied_ones() {
    use crate::bootstrap::params::TEST_INSECURE_BOOT_N11_SINE;
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11_SINE).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let keys = generate_keys(&circuit, &mut keygen, &[], false).unwrap();
    let boot = Bootstrapper::new(circuit, keys).unwrap();
    let eval = boot.evaluator();
    let evalmod = boot.circuit().evalmod();
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
    let slots = 1usize << preset.boot.log_slots;
    let k = evalmod.k;
    let ratio = params.default_scale() / params.q()[0] as f64;
    let u: Vec<Complex64> = (0..slots)
        .map(|i| {
            let big = (i % 29) as f64 - 14.0;
            let m = -1.0 + 2.0 * (i % 89) as f64 / 88.0;
            Complex64::new((big + m * ratio) / k, 0.0)
        })
        .collect();
    let top = params.max_level() - preset.boot.c2s_levels;
    let q_top = params.q()[top] as f64;
    let mut outs = Vec::new();
    for input_scale in [q_top, 2.0 * q_top] {
        let ct = enc
            .encrypt(&encoder.encode_complex(&u, slots, top, input_scale).unwrap())
            .unwrap();
        let out = evalmod.eval(eval, &ct).unwrap();
        assert_eq!(out.level, top - evalmod.depth());
        let got = encoder.decode_complex(&dec.decrypt(&out).unwrap()).unwrap();
        let worst = got
            .iter()
            .zip(&u)
            .map(|(g, x)| (g.re - evalmod.eval_plain(x.re)).abs())
            .fold(0.0, f64::max);
        assert!(
            worst < 2f64.powi(-30),
            "EvalMod from scale 2^{:.3} off by 2^{:.1}",
            input_scale.log2(),
            worst.log2()
        );
        outs.push(out.scale);
    }
    let r = outs[1] / outs[0];
    assert!((r - 2.0).abs() < 2e-9, "relabelled / multiplied scale {r}");
}

/// The back-switch from the sparse secret left in Q_L P for the trace (`Bootstrapper::mod_raise_traced`)
/// against ModRaise with its ModDown followed by `trace_extended` (the session 8 path), on the same
/// raised ciphertext at TEST_INSECURE_BOOT_N11_SPARSE (5 trace rotations, gap 32): same level, and the
/// decryptions, at the bootstrap's label q_0 K gap boost, agree to 2^-30. The two differ only by the
/// rounding of the back-switch's ModDown of d_0 (a few units a coefficient, summed over the 32 images of
/// the trace: ~2^8 units against a label of ~2^60 over N = 2^11 slots); a lost key-switch term or lift
/// is off by ~Delta / label or more. Both also decrypt to the same values as each other's plain
/// trace only up to q_0 I, so the independent check of the whole is `bootstrap_refresh`'s sparse test.
#[test]
fn back_switch_in_the_extended_basis_matches_the_separate_trace() {
    use crate::bootstrap::params::TEST_INSECURE_BOOT_N11_SPARSE;
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11_SPARSE).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
    let rotations = circuit.trace_rotations();
    assert_eq!(rotations.len(), 5);
    let label = params.q()[0] as f64 * preset.boot.k_range * circuit.gap() as f64;
    let boost = circuit.scale_boost(label);
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let keys = generate_keys(&circuit, &mut keygen, &[], false).unwrap();
    let boot = Bootstrapper::new(circuit, keys).unwrap();
    let eval = boot.evaluator();
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
    let slots = 1usize << preset.boot.log_slots;
    let v: Vec<Complex64> = (0..slots)
        .map(|i| Complex64::new(((i * 37 % 101) as f64 / 50.0) - 1.0, 0.0))
        .collect();
    let ct = enc
        .encrypt(
            &encoder
                .encode_complex(&v, slots, 0, params.default_scale())
                .unwrap(),
        )
        .unwrap();
    let separate = boot.mod_raise(&ct, boost).unwrap();
    let mut separate = crate::bootstrap::trace_extended(eval, &rotations, separate).unwrap();
    let mut fused = boot.mod_raise_traced(&ct, boost, &rotations).unwrap();
    assert_eq!(fused.level, params.max_level());
    assert_eq!(fused.level, separate.level);
    for c in [&mut separate, &mut fused] {
        eval.set_scale(c, label * boost as f64).unwrap();
        c.slots = params.max_slots();
    }
    let decode =
        |c: &crate::ckks::Ciphertext| encoder.decode_complex(&dec.decrypt(c).unwrap()).unwrap();
    let (a, b) = (decode(&separate), decode(&fused));
    let largest = a.iter().map(|z| z.norm()).fold(0.0, f64::max);
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).norm())
        .fold(0.0, f64::max);
    eprintln!("back-switch in Q_L P: largest value {largest:e}, difference {worst:e}");
    // The values are t / label of size up to ~K: a non-trivial comparison.
    assert!(largest > 1e-3, "largest decoded value {largest:e}");
    assert!(
        worst < 2f64.powi(-30),
        "fused back-switch and trace off by 2^{:.1}",
        worst.log2()
    );
}

/// Deterministic pseudo-random values in [-1, 1) (xorshift64*), with imaginary parts `imaginary` times
/// as large (the paired bootstrap keeps the real parts only, as the single real-slot one).
fn pseudo_random(slots: usize, seed: u64, imaginary: f64) -> Vec<Complex64> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = move || {
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        let r = state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11;
        2.0 * r as f64 / (1u64 << 53) as f64 - 1.0
    };
    (0..slots)
        .map(|_| {
            let re = next();
            Complex64::new(re, imaginary * next())
        })
        .collect()
}

fn real_parts(x: &[Complex64]) -> Vec<Complex64> {
    x.iter().map(|c| Complex64::new(c.re, 0.0)).collect()
}

/// A full-slot test bootstrapper with its encoder, encryptor and decryptor.
struct PairHarness {
    params: Parameters,
    boot: Bootstrapper,
    encoder: Encoder,
    enc: Encryptor,
    dec: Decryptor,
    slots: usize,
    compute_levels: usize,
}

impl PairHarness {
    fn new(name: &str) -> Self {
        let preset = BootstrapPreset::named(name).unwrap();
        let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
        let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
        let mut keygen = KeyGenerator::new(&params).unwrap();
        let pk = keygen.public_key();
        let keys = generate_keys(&circuit, &mut keygen, &[], false).unwrap();
        let boot = Bootstrapper::new(circuit, keys).unwrap();
        Self {
            encoder: Encoder::new(&params),
            enc: Encryptor::new(&params, pk).unwrap(),
            dec: Decryptor::new(keygen.into_secret_key()).unwrap(),
            slots: 1usize << preset.boot.log_slots,
            compute_levels: preset.compute_levels,
            params,
            boot,
        }
    }

    fn encrypt(&mut self, x: &[Complex64], level: usize, scale: f64) -> crate::ckks::Ciphertext {
        let pt = self
            .encoder
            .encode_complex(x, self.slots, level, scale)
            .unwrap();
        self.enc.encrypt(&pt).unwrap()
    }

    fn decrypt(&self, ct: &crate::ckks::Ciphertext) -> Vec<Complex64> {
        self.encoder
            .decode_complex(&self.dec.decrypt(ct).unwrap())
            .unwrap()
    }
}

/// The paired bootstrap (one CoeffsToSlots, EvalMod on both halves, one SlotsToCoeffs, the split) refreshes
/// two real messages about as precisely as two single real-slot bootstraps of the same ciphertexts, with
/// the same level and scale, keeping the real parts only (the inputs carry imaginary parts of 0.3, which a
/// missing projection would leak into the other output at ~2^-2: far below the bars), and with rotation
/// keys from the circuit's own set. Bars: 20 bits (the target) mean and 17 bits worst slot for
/// both outputs, and, below the single bootstrap's, no more than (mean / worst slot, a maximum over 1024
/// samples being noisier): 0.5 / 1.0 bit with the arcsine (TEST_INSECURE_BOOT_N11: measured within
/// +-0.1); 1.5 / 2.0 bits without it (TEST_INSECURE_BOOT_N11_SINE, BOOT_N16_L14's EvalMod: the sine's
/// cubic error is 2^1.5 larger on the complex coefficient vector of A + iB, whose entries are sums of
/// two messages' coefficients, and averages over N instead of N/2 errors in the output: 1 bit expected,
/// measured 0.7-1.0; at N = 2^16 it does not show, docs/bootstrapping.md session 10).
#[test]
fn paired_bootstrap_matches_two_single_bootstraps() {
    use crate::bootstrap::worst_slot_precision_bits;
    for name in [
        TEST_INSECURE_BOOT_N11,
        super::params::TEST_INSECURE_BOOT_N11_SINE,
    ] {
        let mut h = PairHarness::new(name);
        let circuit = h.boot.circuit().clone();
        assert!(circuit.can_pair(), "{name}");
        let all = circuit.rotations();
        for k in circuit.pair_rotations() {
            assert!(all.contains(&k), "{name}: the pair needs rotation {k}");
        }
        let (mean_bar, worst_bar) = if name == TEST_INSECURE_BOOT_N11 {
            (0.5, 1.0)
        } else {
            (1.5, 2.0)
        };
        let xa = pseudo_random(h.slots, 1, 0.3);
        let xb = pseudo_random(h.slots, 2, 0.3);
        let scale = h.params.default_scale();
        let ca = h.encrypt(&xa, 3, scale);
        let cb = h.encrypt(&xb, 3, scale);
        let (pa, pb) = h.boot.bootstrap_pair_with(&circuit, &ca, &cb).unwrap();
        let sa = h.boot.bootstrap_with(&circuit, &ca).unwrap();
        let sb = h.boot.bootstrap_with(&circuit, &cb).unwrap();
        for (p, s) in [(&pa, &sa), (&pb, &sb)] {
            assert_eq!(p.level(), h.compute_levels, "{name}");
            assert_eq!(p.level(), s.level(), "{name}");
            assert_eq!(p.scale, s.scale, "{name}");
            assert_eq!(p.slots, s.slots, "{name}");
        }
        for (label, pair, single, want) in [
            ("a", &pa, &sa, real_parts(&xa)),
            ("b", &pb, &sb, real_parts(&xb)),
        ] {
            let (got_p, got_s) = (h.decrypt(pair), h.decrypt(single));
            let (mean_p, mean_s) = (precision_bits(&got_p, &want), precision_bits(&got_s, &want));
            let (worst_p, worst_s) = (
                worst_slot_precision_bits(&got_p, &want),
                worst_slot_precision_bits(&got_s, &want),
            );
            let im = mean_abs(got_p.iter().map(|c| c.im));
            eprintln!(
                "{name} {label}: pair {mean_p:.2} bits mean, {worst_p:.2} worst slot; single \
                 {mean_s:.2} / {worst_s:.2}; pair mean |imag| 2^{:.1}",
                im.log2()
            );
            assert!(mean_p >= 20.0 && worst_p >= 17.0, "{name} {label}");
            assert!(mean_p > mean_s - mean_bar, "{name} {label}");
            assert!(worst_p > worst_s - worst_bar, "{name} {label}");
            // z +- conj z are exactly self-conjugate: the outputs are real up to rounding.
            assert!(im < 2f64.powi(-30), "{name} {label}: imag 2^{}", im.log2());
        }
    }
}

/// Neither output of the paired bootstrap leaks into the other: with B = 0 (and A random, then the swap),
/// the zero output stays within the noise of a bootstrap of zero (bar: max |slot| < 2^-17, where a leak of
/// A at even 2^-10 of its size would show; the bootstrap's worst-slot error is ~2^-20 here).
#[test]
fn paired_bootstrap_outputs_do_not_leak_into_each_other() {
    let mut h = PairHarness::new(TEST_INSECURE_BOOT_N11);
    let circuit = h.boot.circuit().clone();
    let x = pseudo_random(h.slots, 7, 0.0);
    let zero = vec![Complex64::new(0.0, 0.0); h.slots];
    let scale = h.params.default_scale();
    let cx = h.encrypt(&x, 2, scale);
    let c0 = h.encrypt(&zero, 2, scale);
    let max_abs = |v: &[Complex64]| v.iter().map(|c| c.norm()).fold(0.0, f64::max);
    for swap in [false, true] {
        let (a, b) = if swap { (&c0, &cx) } else { (&cx, &c0) };
        let (pa, pb) = h.boot.bootstrap_pair_with(&circuit, a, b).unwrap();
        let (message, silent) = if swap { (&pb, &pa) } else { (&pa, &pb) };
        let got = h.decrypt(message);
        let quiet = h.decrypt(silent);
        let bits = precision_bits(&got, &x);
        let leak = max_abs(&quiet);
        eprintln!(
            "swap {swap}: message {bits:.2} bits, zero output max 2^{:.1}",
            leak.log2()
        );
        assert!(bits >= 20.0, "swap {swap}: {bits:.2} bits");
        assert!(leak < 2f64.powi(-17), "swap {swap}: leak 2^{}", leak.log2());
    }
}

/// Operands at different scales: the one at the higher level is aligned exactly to the other's scale
/// (b at 2^41 and level 2, a at the default scale at level 0, then the reverse roles), and both refresh
/// to 20 bits at the default scale; two level-0 operands with different scales are a clear error, and so
/// is a sparse circuit (which `can_pair` reports).
#[test]
fn paired_bootstrap_aligns_different_scales_and_refuses_what_it_cannot_do() {
    let mut h = PairHarness::new(TEST_INSECURE_BOOT_N11);
    let circuit = h.boot.circuit().clone();
    let xa = pseudo_random(h.slots, 3, 0.0);
    let xb = pseudo_random(h.slots, 4, 0.0);
    let scale = h.params.default_scale();
    let ca = h.encrypt(&xa, 0, scale);
    let cb = h.encrypt(&xb, 2, 2.0 * scale * 1.001);
    for (a, b, wa, wb) in [(&ca, &cb, &xa, &xb), (&cb, &ca, &xb, &xa)] {
        let (pa, pb) = h.boot.bootstrap_pair_with(&circuit, a, b).unwrap();
        assert_eq!(pa.scale, scale);
        assert_eq!(pb.scale, scale);
        let (bits_a, bits_b) = (
            precision_bits(&h.decrypt(&pa), wa),
            precision_bits(&h.decrypt(&pb), wb),
        );
        eprintln!("different scales: {bits_a:.2} / {bits_b:.2} bits");
        assert!(
            bits_a >= 20.0 && bits_b >= 20.0,
            "{bits_a:.2} / {bits_b:.2}"
        );
    }
    let cb0 = h.encrypt(&xb, 0, 2.0 * scale);
    let err = h.boot.bootstrap_pair_with(&circuit, &ca, &cb0).unwrap_err();
    assert!(
        matches!(err, crate::error::RuntimeError::ScaleMismatch { .. }),
        "{err}"
    );
    let sparse =
        BootstrapPreset::named(crate::bootstrap::params::TEST_INSECURE_BOOT_N11_SPARSE).unwrap();
    let sparse_circuit = BootstrapCircuit::new(&h.params, &sparse.boot).unwrap();
    assert!(!sparse_circuit.can_pair());
    let err = h
        .boot
        .bootstrap_pair_with(&sparse_circuit, &ca, &ca)
        .unwrap_err();
    assert!(
        matches!(err, crate::error::RuntimeError::Unsupported { .. }),
        "{err}"
    );
}
