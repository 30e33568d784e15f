//! End-to-end bootstrapping at the small test size: precision in bits of refreshed values across the input
//! range [-1, 1], full and sparse packing.

#![allow(clippy::unwrap_used)] // tests may unwrap

use fhec_ir::ckks_params::AllowInsecure;
use fhec_runtime::bootstrap::params::{
    TEST_INSECURE_BOOT_N11, TEST_INSECURE_BOOT_N11_SINE, TEST_INSECURE_BOOT_N11_SPARSE,
};
use fhec_runtime::bootstrap::{
    generate_keys, precision_bits, BootstrapCircuit, BootstrapPreset, Bootstrapper,
};
use fhec_runtime::ckks::{Decryptor, Encoder, Encryptor, KeyGenerator, Parameters};
use num_complex::Complex64;

fn values(slots: usize) -> Vec<Complex64> {
    // Real values sweeping [-1, 1], including both ends and 0.
    (0..slots)
        .map(|i| Complex64::new(-1.0 + 2.0 * i as f64 / (slots - 1) as f64, 0.0))
        .collect()
}

fn refresh(preset_name: &str) -> f64 {
    let preset = BootstrapPreset::named(preset_name).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
    assert_eq!(circuit.output_level(), preset.compute_levels);
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let keys = generate_keys(&circuit, &mut keygen, &[], false).unwrap();
    let boot = Bootstrapper::new(circuit, keys).unwrap();
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
    let slots = 1usize << preset.boot.log_slots;
    let x = values(slots);
    let ct = enc
        .encrypt(
            &encoder
                .encode_complex(&x, slots, 0, params.default_scale())
                .unwrap(),
        )
        .unwrap();
    let out = boot.bootstrap(&ct).unwrap();
    assert_eq!(out.level(), preset.compute_levels);
    assert_eq!(out.slots(), slots);
    let got = encoder.decode_complex(&dec.decrypt(&out).unwrap()).unwrap();
    let worst = got
        .iter()
        .zip(&x)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    let bits = precision_bits(&got, &x);
    eprintln!(
        "{preset_name}: mean precision {bits:.2} bits, worst error 2^{:.2}",
        worst.log2()
    );
    // The refreshed values must still compute: one multiplication at the new level.
    let sq = boot.evaluator().mul_relin_rescale(&out, &out).unwrap();
    let got_sq = encoder.decode_complex(&dec.decrypt(&sq).unwrap()).unwrap();
    let want_sq: Vec<Complex64> = x.iter().map(|v| v * v).collect();
    assert!(precision_bits(&got_sq, &want_sq) > 15.0);
    // Bootstrapping again, from a level above 0 and a scale that is not the default (s^2 / q after the
    // product): the circuit must drop the level and account for the scale.
    assert_ne!(sq.scale(), params.default_scale());
    let again = boot.bootstrap(&sq).unwrap();
    assert_eq!(again.level(), preset.compute_levels);
    let got_again = encoder
        .decode_complex(&dec.decrypt(&again).unwrap())
        .unwrap();
    let bits_again = precision_bits(&got_again, &want_sq);
    eprintln!("{preset_name}: x^2 bootstrapped again: {bits_again:.2} bits");
    assert!(bits_again > 18.0, "second bootstrap {bits_again:.2} bits");
    assert!(
        worst < 2f64.powi(-14),
        "{preset_name}: worst error {worst:e}"
    );
    bits
}

// Fresh encryption at scale 2^40 and N = 2^11 gives ~28 bits; the bootstrap adds the EvalMod rounding and
// the key-switching noise. 20 bits is the target; a broken step gives ~0 bits.
#[test]
fn bootstrap_full_packing_precision() {
    let bits = refresh(TEST_INSECURE_BOOT_N11);
    assert!(bits >= 20.0, "mean precision {bits:.2} bits");
}

#[test]
fn bootstrap_sparse_packing_precision() {
    let bits = refresh(TEST_INSECURE_BOOT_N11_SPARSE);
    assert!(bits >= 20.0, "mean precision {bits:.2} bits");
}

#[test]
fn bootstrap_sine_full_packing_precision() {
    let bits = refresh(TEST_INSECURE_BOOT_N11_SINE);
    assert!(bits >= 20.0, "mean precision {bits:.2} bits");
}
