//! BOOT_N16_L14, the preset whose EvalMod ends with the sine (no arcsine): its level budget and
//! security, its EvalMod polynomial in f64, and the refresh of its 2^11 twin across the input range.

#![allow(clippy::unwrap_used)] // tests may unwrap

use fhec_ir::ckks_params::AllowInsecure;
use fhec_runtime::bootstrap::params::{
    log2_failure_probability, BOOT_N16, BOOT_N16_L14, BOOT_N16_L14_SPARSE,
    TEST_INSECURE_BOOT_N11_SINE,
};
use fhec_runtime::bootstrap::{BootstrapPreset, EvalModPoly};

#[test]
fn the_l14_presets_leave_the_promised_levels_at_128_bits() {
    let preset = BootstrapPreset::named(BOOT_N16_L14).unwrap();
    // C2S 3 + EvalMod 8 (Chebyshev 6, double angles 2) + S2C 3.
    assert_eq!(preset.boot.evalmod_depth(), 8);
    assert_eq!(preset.boot.depth(), 14);
    assert_eq!(preset.compute_levels, 14);
    assert_eq!(preset.literal.max_level(), 14 + 14);
    let log_qp: u32 = preset
        .literal
        .log_q
        .iter()
        .chain(&preset.literal.log_p)
        .sum();
    assert_eq!(log_qp, 1750);
    let report = preset.literal.check(AllowInsecure::No).unwrap();
    assert!(report.secure_128);
    // The same ring, secret, q_0, scale, special primes and digits as BOOT_N16_L10: only the primes
    // above q_0 differ (so the encapsulation and its security argument are the same).
    let l10 = BootstrapPreset::named(BOOT_N16).unwrap();
    let (a, b) = (&preset.literal, &l10.literal);
    assert_eq!(
        (a.log_n, a.log_slots, &a.log_p, a.dnum, a.log_q[0]),
        (b.log_n, b.log_slots, &b.log_p, b.dnum, b.log_q[0])
    );
    assert_eq!(
        (&a.secret, a.log_default_scale),
        (&b.secret, b.log_default_scale)
    );
    assert_eq!(preset.boot.k_range, l10.boot.k_range);
    assert_eq!(
        preset.boot.ephemeral_hamming_weight,
        l10.boot.ephemeral_hamming_weight
    );
    // The failure probability is the same as BOOT_N16_L10's (same N, h' and K).
    assert!(log2_failure_probability(1 << 16, 32, preset.boot.k_range) < -50.0);
    // The sparse-slot variants: everything but the slot count is BOOT_N16_L14's.
    for &(name, log_slots) in &BOOT_N16_L14_SPARSE {
        let sparse = BootstrapPreset::named(name).unwrap();
        assert_eq!((sparse.name, sparse.boot.log_slots), (name, log_slots));
        let mut as_full = sparse.literal.clone();
        as_full.log_slots = preset.literal.log_slots;
        assert_eq!(as_full, preset.literal, "{name}");
        assert_eq!(sparse.compute_levels, 14);
        assert_eq!(sparse.boot.depth(), 14, "{name}");
        assert!(sparse.literal.check(AllowInsecure::No).unwrap().secure_128);
    }
    // The 2^11 twin: the same circuit (but its slots), 2 levels left, refused as insecure.
    let twin = BootstrapPreset::named(TEST_INSECURE_BOOT_N11_SINE).unwrap();
    let mut boot = twin.boot.clone();
    boot.log_slots = preset.boot.log_slots;
    assert_eq!(boot, preset.boot);
    assert_eq!(twin.literal.max_level(), twin.compute_levels + 14);
    assert!(twin.literal.check(AllowInsecure::No).is_err());
}

#[test]
fn the_sine_evalmod_reduces_modulo_q0_up_to_its_cubic_term() {
    let p = EvalModPoly::new(16.0, 55, 2, false);
    assert_eq!(p.depth(), 8);
    // Degree 55 on an argument range of 2 pi 16 / 4 = 25 rad: 2^-42.3 in f64 after the two double
    // angles (measured with numpy; 2^-41.8 for BOOT_N16_L10's degree 39 with 3); 2^-40 bounds it.
    let err = p.max_error(20_000);
    assert!(err < 2f64.powi(-40), "max error {err:e}");
    // t = Delta m + q0 I with q0 = 2^50, Delta = 2^40, |m| <= 1, |I| <= 15: the output is
    // sin(2 pi Delta m / q0) / (2 pi Delta / q0) = m - (2 pi Delta / q0)^2 m^3 / 6 + O(m^5 2^-33).
    let (q0, delta) = (2f64.powi(50), 2f64.powi(40));
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut worst = 0f64;
    for i in -15..=15 {
        for step in 0..=40 {
            let m = -1.0 + step as f64 / 20.0;
            let t = delta * m + q0 * f64::from(i);
            let got = p.eval_plain(t / (q0 * 16.0)) * q0 / (two_pi * delta);
            let cubic = (two_pi * delta / q0).powi(2) * m.powi(3) / 6.0;
            worst = worst.max((got - (m - cubic)).abs());
        }
    }
    // The polynomial error 2^-40 times q0 / (2 pi Delta) = 2^7.3, plus the quintic term
    // (2 pi 2^-10)^4 / 120 ~ 2^-44: 2^-30 bounds both. The cubic term itself is ~2^-17.3 at |m| = 1.
    assert!(worst < 2f64.powi(-30), "worst {worst:e}");
}
