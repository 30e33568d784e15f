//! Bootstrapping parameters and presets: the CKKS literal whose chain holds the bootstrapping levels on top
//! of the computation levels, and the shape of the bootstrapping circuit.
//!
//! Chain layout, bottom to top: q_0 (50 bits: Delta = 2^40 times |m| <= 1 is 2^-10 of q_0, where the
//! arcsine-corrected sine is linear to 2^-33), the
//! computation levels, SlotsToCoeffs, EvalMod, CoeffsToSlots. A bootstrapped ciphertext comes out at level
//! `compute_levels`, i.e. with that many multiplications available before the next bootstrap.
//!
//! Security. The main secret is uniform ternary (dense), so the HE standard table applies to the whole QP
//! (checked by `CkksParamsLiteral::check`). Bootstrapping uses sparse-secret encapsulation (Bossuat,
//! Troncoso-Pastoriza, Hubaux, "Bootstrapping for approximate homomorphic encryption with negligible
//! failure-probability by using sparse-secret encapsulation", ACNS 2022): at level 0 the ciphertext is
//! switched to an ephemeral sparse secret (Hamming weight h') with a key that lives modulo q_0 p' only, then
//! raised, then switched back to the dense secret with a key modulo QP that encrypts the sparse secret under
//! the dense one. The sparse secret is therefore only ever exposed in an RLWE instance of modulus q_0 p'
//! (about 2^110), far below the HE standard's 2^881 bound for dense secrets at N = 2^15, and the paper's
//! parameters use the same shape (h' = 32, modulus q_0 P of two primes) at 128 bits. We did not rerun the
//! lattice estimator for our exact modulus; see docs/bootstrapping.md.

use fhec_ir::ckks_params::{CkksParamsLiteral, SecretDistribution};
use fhec_ir::plan::{BootstrapSpec, EvalModError};

use crate::error::RuntimeError;

/// The shape of the bootstrapping circuit.
#[derive(Clone, Debug, PartialEq)]
pub struct BootstrapParams {
    /// log2 of the message slot count n (n = N/2: full packing; smaller: sparse).
    pub log_slots: u32,
    /// Levels (merged DFT groups) of CoeffsToSlots and of SlotsToCoeffs.
    pub c2s_levels: usize,
    pub s2c_levels: usize,
    /// EvalMod range bound K (|t / q_0| < K), Chebyshev degree and double angles.
    pub k_range: f64,
    pub cheb_degree: usize,
    pub double_angles: u32,
    /// Whether EvalMod ends with the arcsine correction y + y^3 / 6.
    pub arcsine: bool,
    /// Hamming weight of the ephemeral sparse secret and bit size of its special prime p'.
    pub ephemeral_hamming_weight: usize,
    pub ephemeral_prime_bits: u32,
    /// Whether the slots carry real values (fhec's circuits): with full packing EvalMod then runs once,
    /// on the real half of the coefficients, instead of twice, and the imaginary parts of the input are
    /// dropped (a bootstrapped ciphertext holds the real parts). With sparse packing it changes nothing.
    pub real_slots: bool,
}

/// A named bootstrapping preset: the CKKS literal and the circuit shape.
#[derive(Clone, Debug, PartialEq)]
pub struct BootstrapPreset {
    pub name: &'static str,
    pub literal: CkksParamsLiteral,
    pub boot: BootstrapParams,
    /// Levels left for computation after a bootstrap.
    pub compute_levels: usize,
}

/// The 128-bit secure preset: N = 2^16, 2^15 slots, 10 computation levels.
pub const BOOT_N16: &str = "BOOT_N16_L10";
/// The 128-bit secure preset with the shorter EvalMod (no arcsine, 2 double angles, degree 55): the same
/// ring, secret and key shape, 14 computation levels.
pub const BOOT_N16_L14: &str = "BOOT_N16_L14";
/// Small test-only presets (insecure; need `AllowInsecure::YesForTestsOnly`).
pub const TEST_INSECURE_BOOT_N11: &str = "TEST_INSECURE_BOOT_N11";
pub const TEST_INSECURE_BOOT_N11_SPARSE: &str = "TEST_INSECURE_BOOT_N11_SPARSE";
/// BOOT_N16_L14's circuit (EvalMod without arcsine) at N = 2^11, full packing, 2 computation levels.
pub const TEST_INSECURE_BOOT_N11_SINE: &str = "TEST_INSECURE_BOOT_N11_SINE";

/// Every preset with a chain of its own (the sparse-slot variants share their base preset's literal),
/// so that a plan's parameters name at most one of them.
pub const BASE_PRESETS: [&str; 5] = [
    BOOT_N16,
    BOOT_N16_L14,
    TEST_INSECURE_BOOT_N11,
    TEST_INSECURE_BOOT_N11_SPARSE,
    TEST_INSECURE_BOOT_N11_SINE,
];

/// Sparse-slot variants of `BOOT_N16_L10`: the same chain, secret, key shape and output level (10 levels
/// left), with a bootstrapping circuit for 2^k message slots (k = 4..14, `BOOT_N16_L10_S<k>`). A plan
/// value whose slots repeat with period n <= 2^k is exactly such a sparse packing (a polynomial in
/// X^(N/2^(k+1))), so it can be refreshed by the smaller circuit (trace, then DFTs over 2^(k+1) slots).
pub const BOOT_N16_SPARSE: [(&str, u32); 11] = [
    ("BOOT_N16_L10_S4", 4),
    ("BOOT_N16_L10_S5", 5),
    ("BOOT_N16_L10_S6", 6),
    ("BOOT_N16_L10_S7", 7),
    ("BOOT_N16_L10_S8", 8),
    ("BOOT_N16_L10_S9", 9),
    ("BOOT_N16_L10_S10", 10),
    ("BOOT_N16_L10_S11", 11),
    ("BOOT_N16_L10_S12", 12),
    ("BOOT_N16_L10_S13", 13),
    ("BOOT_N16_L10_S14", 14),
];

/// The sparse-slot variants of `BOOT_N16_L14` (`BOOT_N16_L14_S<k>`), as `BOOT_N16_SPARSE` for L10.
pub const BOOT_N16_L14_SPARSE: [(&str, u32); 11] = [
    ("BOOT_N16_L14_S4", 4),
    ("BOOT_N16_L14_S5", 5),
    ("BOOT_N16_L14_S6", 6),
    ("BOOT_N16_L14_S7", 7),
    ("BOOT_N16_L14_S8", 8),
    ("BOOT_N16_L14_S9", 9),
    ("BOOT_N16_L14_S10", 10),
    ("BOOT_N16_L14_S11", 11),
    ("BOOT_N16_L14_S12", 12),
    ("BOOT_N16_L14_S13", 13),
    ("BOOT_N16_L14_S14", 14),
];

const Q0_BITS: u32 = 50;
const COMPUTE_BITS: u32 = 40;
const S2C_BITS: u32 = 40;
/// EvalMod and CoeffsToSlots run on values u = t / (q_0 K) whose errors reach m multiplied by
/// q_0 K / Delta = 2^14: their scales must be ~2^60 for 20 bits after bootstrapping (measured: 50-bit primes
/// there gave 12 bits at N = 2^11, 60-bit ones 23.5). P matches them so that key switching stays exact.
const EVALMOD_BITS: u32 = 60;
const C2S_BITS: u32 = 60;
const P_BITS: u32 = 60;

/// EvalMod's shape: the Chebyshev degree, the double angles and whether the arcsine follows.
#[derive(Clone, Copy, Debug, PartialEq)]
struct EvalModShape {
    cheb_degree: usize,
    double_angles: u32,
    arcsine: bool,
}

/// BOOT_N16_L10's EvalMod, 11 levels: degree 39, 3 double angles (sine error ~2^-42; the double angles
/// multiply every error by up to 4 each, so fewer is more precise), the arcsine correction.
const EVALMOD_ARCSINE: EvalModShape = EvalModShape {
    cheb_degree: 39,
    double_angles: 3,
    arcsine: true,
};

/// BOOT_N16_L14's EvalMod, 8 levels: degree 55 with 2 double angles has the same sine error as degree
/// 39 with 3 (2^-42.3 against 2^-41.8 on [-1, 1], f64) in the same 6 levels of the splitting scheme
/// (55 is the largest degree whose split p = q T_32 + r keeps q within 5 levels), and no arcsine:
/// 3 levels of 60 bits freed, 4 computation primes of 40 bits bought. The sine's curvature is left
/// as a systematic error, -(2 pi t / q_0)^2 / 6 of every coefficient t, which the plan's simulator
/// models (`fhec_ir::plan::simulate::evalmod_model`) and the compiler's bootstrap-input scaling
/// trades against the noise.
const EVALMOD_SINE: EvalModShape = EvalModShape {
    cheb_degree: 55,
    double_angles: 2,
    arcsine: false,
};

/// BOOT_N16_L14's full-slot refresh noise, absolute at the input's label: 21.43-21.44 bits mean at
/// 2^16 (3 runs, random inputs in [-1, 1]; BOOT_N16_L10 21.08-21.09 in the same runs), with the
/// margin L10's 9.5e-7 has over its mean (1.1 bits): 2^-20.3. The sine's cubic term is not in it
/// (random messages have small coefficients; the simulator models it).
const SINE_NOISE: f64 = 7.6e-7;

/// BOOT_N16_L14's sparse-slot noise: 24.46 bits at 2^9 slots (BOOT_N16_L10_S9: 24.36), so L10's
/// 2^-24 (`fhec_ir::plan::DEFAULT_SPARSE_BOOTSTRAP_NOISE`).
const SINE_SPARSE_NOISE: f64 = fhec_ir::plan::DEFAULT_SPARSE_BOOTSTRAP_NOISE;

/// The circuit of a preset: K = 16 (failure probability in docs/bootstrapping.md), `evalmod`, 3 + 3 DFT
/// levels.
fn circuit(log_slots: u32, evalmod: EvalModShape) -> BootstrapParams {
    BootstrapParams {
        log_slots,
        c2s_levels: 3,
        s2c_levels: 3,
        k_range: 16.0,
        cheb_degree: evalmod.cheb_degree,
        double_angles: evalmod.double_angles,
        arcsine: evalmod.arcsine,
        ephemeral_hamming_weight: 32,
        ephemeral_prime_bits: 61,
        real_slots: true,
    }
}

impl BootstrapParams {
    /// Levels EvalMod consumes.
    pub fn evalmod_depth(&self) -> usize {
        crate::bootstrap::evalmod::EvalModPoly::new(
            self.k_range,
            self.cheb_degree,
            self.double_angles,
            self.arcsine,
        )
        .depth()
    }

    /// Levels one bootstrap consumes from the top of the chain.
    pub fn depth(&self) -> usize {
        self.c2s_levels + self.evalmod_depth() + self.s2c_levels
    }
}

/// The chain q_0, compute, S2C, EvalMod, C2S for a circuit.
fn chain(boot: &BootstrapParams, compute_levels: usize) -> Vec<u32> {
    let mut q = vec![Q0_BITS];
    q.extend(std::iter::repeat_n(COMPUTE_BITS, compute_levels));
    q.extend(std::iter::repeat_n(S2C_BITS, boot.s2c_levels));
    q.extend(std::iter::repeat_n(EVALMOD_BITS, boot.evalmod_depth()));
    q.extend(std::iter::repeat_n(C2S_BITS, boot.c2s_levels));
    q
}

impl BootstrapPreset {
    /// A named preset:
    /// - `BOOT_N16_L10`: N = 2^16, 2^15 slots, q = 50 + 10x40 (compute) + 3x40 (S2C) + 11x60 (EvalMod)
    ///   + 3x60 (C2S), P = 6x60, dnum 5: log2(QP) <= 1770 of the 1772 allowed, dense ternary secret.
    /// - `BOOT_N16_L14`: the same ring with q = 50 + 14x40 + 3x40 + 8x60 (EvalMod without arcsine)
    ///   + 3x60, P = 6x60, dnum 5: log2(QP) <= 1750.
    /// - `TEST_INSECURE_BOOT_N11`: N = 2^11 with full packing (2^10 slots), 2 compute levels.
    /// - `TEST_INSECURE_BOOT_N11_SPARSE`: the same ring with 2^5 slots.
    /// - `TEST_INSECURE_BOOT_N11_SINE`: BOOT_N16_L14's circuit at N = 2^11, 2^10 slots, 2 compute levels.
    /// - `BOOT_N16_L10_S<k>`, `BOOT_N16_L14_S<k>` (k = 4..14): the sparse-slot variants.
    pub fn named(name: &str) -> Result<Self, RuntimeError> {
        let make = |name: &'static str,
                    log_n: u32,
                    log_slots: u32,
                    evalmod: EvalModShape,
                    compute: usize,
                    dnum: u32,
                    p_count: usize| {
            let boot = circuit(log_slots, evalmod);
            let literal = CkksParamsLiteral {
                log_n,
                log_q: chain(&boot, compute),
                log_p: vec![P_BITS; p_count],
                log_default_scale: COMPUTE_BITS,
                log_slots,
                secret: SecretDistribution::UniformTernary,
                error_std_dev: 3.2,
                dnum,
            };
            Self {
                name,
                literal,
                boot,
                compute_levels: compute,
            }
        };
        let l10 = || make(BOOT_N16, 16, 15, EVALMOD_ARCSINE, 10, 5, 6);
        let l14 = || make(BOOT_N16_L14, 16, 15, EVALMOD_SINE, 14, 5, 6);
        if let Some(&(sparse_name, log_slots)) = BOOT_N16_SPARSE.iter().find(|(n, _)| *n == name) {
            return l10().with_log_slots(sparse_name, log_slots);
        }
        if let Some(&(sparse_name, log_slots)) =
            BOOT_N16_L14_SPARSE.iter().find(|(n, _)| *n == name)
        {
            return l14().with_log_slots(sparse_name, log_slots);
        }
        match name {
            BOOT_N16 => Ok(l10()),
            BOOT_N16_L14 => Ok(l14()),
            TEST_INSECURE_BOOT_N11 => Ok(make(
                TEST_INSECURE_BOOT_N11,
                11,
                10,
                EVALMOD_ARCSINE,
                2,
                3,
                7,
            )),
            TEST_INSECURE_BOOT_N11_SPARSE => Ok(make(
                TEST_INSECURE_BOOT_N11_SPARSE,
                11,
                5,
                EVALMOD_ARCSINE,
                2,
                3,
                7,
            )),
            TEST_INSECURE_BOOT_N11_SINE => Ok(make(
                TEST_INSECURE_BOOT_N11_SINE,
                11,
                10,
                EVALMOD_SINE,
                2,
                3,
                7,
            )),
            _ => Err(RuntimeError::Params(
                fhec_ir::ckks_params::CkksParamsError::UnknownPreset {
                    name: name.to_string(),
                    known: BASE_PRESETS
                        .into_iter()
                        .chain(BOOT_N16_SPARSE.iter().map(|(n, _)| *n))
                        .chain(BOOT_N16_L14_SPARSE.iter().map(|(n, _)| *n))
                        .collect::<Vec<_>>()
                        .join(", "),
                },
            )),
        }
    }

    /// What a plan compiled for this preset declares about its bootstraps: output level
    /// `compute_levels` (which the circuit's depth leaves by construction of the chain, tested for
    /// every preset), inputs at any level with |m| <= 1 (as `Bootstrapper::bootstrap` states), its
    /// EvalMod's error model and its measured noise.
    pub fn plan_spec(&self) -> BootstrapSpec {
        let spec = BootstrapSpec::new(self.compute_levels as u32, 0, 1.0);
        if self.boot.arcsine {
            // BOOT_N16_L10's model and noise are the spec's defaults.
            spec
        } else {
            spec.with_error_model(EvalModError::SineCubic, SINE_NOISE, SINE_SPARSE_NOISE)
        }
    }
}

impl BootstrapPreset {
    /// This preset with a bootstrapping circuit for 2^`log_slots` message slots (sparse packing when
    /// below N/2): the chain, the secret and the key shape are unchanged, so the security, the output
    /// level and the keys' sizes are this preset's. Only the literal's default slot count and the
    /// circuit's DFT size change (the circuit adds the trace; its depth does not depend on the slots).
    pub fn with_log_slots(&self, name: &'static str, log_slots: u32) -> Result<Self, RuntimeError> {
        let max = self.literal.log_n - 1;
        if log_slots == 0 || log_slots > max {
            return Err(RuntimeError::SlotCount {
                slots: 1usize << log_slots.min(usize::BITS - 1),
                max: 1usize << max,
            });
        }
        let mut preset = self.clone();
        preset.name = name;
        preset.literal.log_slots = log_slots;
        preset.boot.log_slots = log_slots;
        Ok(preset)
    }
}

/// Probability that one bootstrap fails (some |t_k / q_0| >= K), by the Gaussian approximation of the sum
/// of h' + 1 uniforms on [-1/2, 1/2] (variance (h' + 1) / 12; the true tail is lighter) and a union bound
/// over the N coefficients. Returned as log2.
pub fn log2_failure_probability(n: usize, hamming_weight: usize, k: f64) -> f64 {
    let sigma = ((hamming_weight as f64 + 1.0) / 12.0).sqrt();
    let z = k / (sigma * std::f64::consts::SQRT_2);
    // log erfc(z) ≈ -z^2 - ln(z sqrt(pi)) for large z (asymptotic, accurate for z > 3).
    let ln_tail = -z * z - (z * std::f64::consts::PI.sqrt()).ln();
    (n as f64).log2() + ln_tail / std::f64::consts::LN_2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sparse_presets_keep_the_chain_security_and_output_level() {
        let full = BootstrapPreset::named(BOOT_N16).unwrap();
        for &(name, log_slots) in &BOOT_N16_SPARSE {
            let sparse = BootstrapPreset::named(name).unwrap();
            assert_eq!(sparse.name, name);
            assert_eq!(sparse.boot.log_slots, log_slots);
            assert_eq!(sparse.literal.log_slots, log_slots);
            // Everything but the slot count is BOOT_N16_L10's: chain, P, dnum, secret.
            let mut as_full = sparse.literal.clone();
            as_full.log_slots = full.literal.log_slots;
            assert_eq!(as_full, full.literal, "{name}");
            assert_eq!(sparse.compute_levels, full.compute_levels);
            assert_eq!(sparse.boot.depth(), full.boot.depth(), "{name}");
            sparse
                .literal
                .check(fhec_ir::ckks_params::AllowInsecure::No)
                .unwrap();
        }
        assert!(
            full.with_log_slots("BAD", 16).is_err(),
            "2^16 slots at N = 2^16"
        );
        assert!(full.with_log_slots("BAD", 0).is_err());
    }
}
