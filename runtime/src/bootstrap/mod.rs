//! CKKS bootstrapping: refreshes a ciphertext at level 0 into one at `compute_levels`, so that circuits
//! of any depth run.
//!
//! Steps (docs/bootstrapping.md has the derivations and the level budget):
//! 1. sparse-secret encapsulation: switch the level-0 ciphertext to an ephemeral sparse secret s';
//! 2. ModRaise: read its residues mod q_0 as integers mod Q_L; it now decrypts to t = Delta m + q_0 I with
//!    |I| < K, and is switched back to the dense secret;
//! 3. for sparse slot counts, the trace over the automorphisms fixing the slot subring;
//! 4. CoeffsToSlots (`dft`, evaluated by `lintrans`), then the real/imaginary split by conjugation;
//! 5. EvalMod (`evalmod`) removes q_0 I;
//! 6. SlotsToCoeffs back to the slot encoding of m.
//!
//! With full packing and `real_slots` (all presets) the input is first projected onto its real parts
//! (x + conj x at level 0), which makes its coefficients antisymmetric; then the real half of the
//! coefficients determines the rest, EvalMod runs once instead of twice, and SlotsToCoeffs on that half
//! (constant coefficient halved) ends with y + conj y (`dft::halve_constant_coefficient` has the
//! derivation).

pub mod bench;
pub mod dft;
pub mod evalmod;
pub mod keys;
pub mod lintrans;
pub mod params;
pub mod profile;
pub mod subring;
#[cfg(test)]
mod tests;

use num_complex::Complex64;

use crate::ckks::keys::SwitchingKey;
use crate::ckks::keyswitch::{check_key_level, decompose, switch_key};
use crate::ckks::{Ciphertext, Encoder, Evaluator, Parameters};
use crate::error::RuntimeError;
use crate::ring::{Form, RingContext, RnsPoly};

pub use dft::SlotLayout;
pub use evalmod::EvalModPoly;
pub use keys::{BootstrapKeyGenerator, BootstrappingKeys, SparseSwitchKey};
pub use lintrans::{BsgsPlan, GiantSteps, LinearTransform};
pub use params::{BootstrapParams, BootstrapPreset};

/// The key-independent part of bootstrapping: the DFT plans, the EvalMod polynomial and the rotations they
/// need. The client builds it to know which keys to generate; the server to evaluate.
#[derive(Clone, Debug)]
pub struct BootstrapCircuit {
    params: Parameters,
    boot: BootstrapParams,
    layout: SlotLayout,
    c2s: Vec<BsgsPlan>,
    s2c: Vec<BsgsPlan>,
    /// SlotsToCoeffs' first stage for a complex message (`Bootstrapper::bootstrap_pair_with`): without
    /// the real-slot halving of the constant coefficient, and with a factor 1/2 so that the final split
    /// z +- conj z gives the two messages, not twice them. Same offsets, giant step and scheme as
    /// `s2c[0]`, hence the same rotations; its diagonals keep their short periods (the halving of one
    /// entry made `s2c[0]`'s full-length), so it holds little memory. Full real-slot circuits only.
    s2c_pair_first: Option<BsgsPlan>,
    evalmod: EvalModPoly,
}

impl BootstrapCircuit {
    pub fn new(params: &Parameters, boot: &BootstrapParams) -> Result<Self, RuntimeError> {
        let slots = 1usize << boot.log_slots;
        if slots > params.max_slots() || boot.log_slots == 0 {
            return Err(RuntimeError::SlotCount {
                slots,
                max: params.max_slots(),
            });
        }
        let layout = SlotLayout {
            slots,
            n_ring: params.n(),
        };
        let evalmod = EvalModPoly::new(
            boot.k_range,
            boot.cheb_degree,
            boot.double_angles,
            boot.arcsine,
        );
        let depth = boot.c2s_levels + evalmod.depth() + boot.s2c_levels;
        if params.max_level() < depth {
            return Err(RuntimeError::LevelTooLow {
                op: "bootstrapping parameters",
                level: params.max_level(),
                needed: depth,
            });
        }
        // Diagonals are kept as subring coefficients: every use is then one NTT per limb, no FFT.
        let encoder = Encoder::new(params);
        let prepare = |t: &LinearTransform| t.bsgs_plan().with_slot_coefficients(&encoder);
        // CoeffsToSlots output: half the coefficient vector (the conjugate sum doubles it).
        let c2s = dft::coeffs_to_slots(layout, boot.c2s_levels, 0.5)
            .iter()
            .map(prepare)
            .collect::<Result<_, _>>()?;
        // SlotsToCoeffs input: sin(2 pi t / q_0) ≈ 2 pi Delta m / q_0, at the reference Delta.
        let factor = params.q()[0] as f64 / (2.0 * std::f64::consts::PI * params.default_scale());
        let mut s2c_maps = dft::slots_to_coeffs(layout, boot.s2c_levels, factor);
        let pair_first = (boot.real_slots && layout.is_full())
            .then(|| s2c_maps.first().cloned())
            .flatten()
            .map(|first| first.scaled(Complex64::new(0.5, 0.0)));
        if boot.real_slots && layout.is_full() {
            if let Some(first) = s2c_maps.first_mut() {
                *first = first.after(&dft::halve_constant_coefficient(layout));
            }
        }
        let s2c: Vec<BsgsPlan> = s2c_maps.iter().map(prepare).collect::<Result<_, _>>()?;
        let s2c_pair_first = match (pair_first, s2c.first()) {
            (Some(t), Some(real)) => Some(
                t.bsgs_plan_with(real.giant_step(), real.scheme())
                    .with_slot_coefficients(&encoder)?,
            ),
            _ => None,
        };
        Ok(Self {
            params: params.clone(),
            boot: boot.clone(),
            layout,
            c2s,
            s2c,
            s2c_pair_first,
            evalmod,
        })
    }

    /// Whether `Bootstrapper::bootstrap_pair_with` accepts this circuit (full packing, real slots).
    pub fn can_pair(&self) -> bool {
        self.layout.is_full() && self.boot.real_slots && self.s2c_pair_first.is_some()
    }

    /// The rotations the paired bootstrap uses (a subset of `rotations()`: the tests check it).
    pub fn pair_rotations(&self) -> Vec<i64> {
        let mut v: Vec<i64> = self
            .c2s
            .iter()
            .chain(self.s2c_pair_first.iter())
            .chain(self.s2c.iter().skip(1))
            .flat_map(BsgsPlan::rotations)
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// Bytes of the stored diagonals of the paired bootstrap's own SlotsToCoeffs first stage (held on
    /// top of `diagonal_bytes`).
    pub fn pair_diagonal_bytes(&self) -> usize {
        self.s2c_pair_first
            .as_ref()
            .map_or(0, BsgsPlan::diagonal_bytes)
    }

    pub fn params(&self) -> &Parameters {
        &self.params
    }
    pub fn boot_params(&self) -> &BootstrapParams {
        &self.boot
    }
    pub fn layout(&self) -> SlotLayout {
        self.layout
    }
    pub fn evalmod(&self) -> &EvalModPoly {
        &self.evalmod
    }

    /// Levels one bootstrap consumes.
    pub fn depth(&self) -> usize {
        self.c2s.len() + self.evalmod.depth() + self.s2c.len()
    }

    /// The level of a bootstrapped ciphertext.
    pub fn output_level(&self) -> usize {
        self.params.max_level() - self.depth()
    }

    /// The power of two that lifts a raised ciphertext's scale `label` to about the top prime (1 if it is
    /// there already): see `Bootstrapper::bootstrap_timed`.
    fn scale_boost(&self, label: f64) -> u64 {
        let top = self.params.q()[self.params.max_level()] as f64;
        let log = (top / label).log2().floor();
        if log >= 1.0 {
            1u64 << (log as u32).min(20)
        } else {
            1
        }
    }

    /// Ratio gap = N / (2n) of the sparse packing (1 when full).
    fn gap(&self) -> usize {
        self.params.n() / 2 / self.layout.slots
    }

    fn trace_rotations(&self) -> Vec<i64> {
        let n = self.layout.slots;
        (0..self.gap().trailing_zeros())
            .map(|i| (n << i) as i64)
            .collect()
    }

    /// The left rotations whose Galois keys bootstrapping needs (conjugation comes on top).
    pub fn rotations(&self) -> Vec<i64> {
        let mut v: Vec<i64> = self
            .c2s
            .iter()
            .chain(&self.s2c)
            .flat_map(BsgsPlan::rotations)
            .chain(self.trace_rotations())
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// Per DFT transform (CoeffsToSlots' then SlotsToCoeffs'): its giant step and the key switches one
    /// evaluation costs (hoisted baby rotations + giant rotations), for the benchmark's `--plan`.
    pub fn transform_shapes(&self) -> Vec<(&'static str, usize, usize)> {
        let shape =
            |name: &'static str| move |p: &BsgsPlan| (name, p.giant_step(), p.rotation_count());
        self.c2s
            .iter()
            .map(shape("c2s"))
            .chain(self.s2c.iter().map(shape("s2c")))
            .collect()
    }

    /// Key switches of one bootstrap: the back-switch from the sparse secret, the real-slot projection
    /// (full packing), the trace, the DFTs' rotations and conjugations, EvalMod's relinearisations.
    pub fn key_switch_count(&self) -> usize {
        let full_real = self.layout.is_full() && self.boot.real_slots;
        let conjugations = if full_real { 3 } else { 1 };
        let dft: usize = self
            .c2s
            .iter()
            .chain(&self.s2c)
            .map(BsgsPlan::rotation_count)
            .sum();
        1 + conjugations + self.trace_rotations().len() + dft + self.evalmod.relinearizations()
    }

    /// Bytes of the stored diagonals of all DFT plans.
    pub fn diagonal_bytes(&self) -> usize {
        self.c2s
            .iter()
            .chain(&self.s2c)
            .map(BsgsPlan::diagonal_bytes)
            .sum()
    }

    /// Plaintext diagonals per bootstrap (encoded on the fly).
    pub fn diagonal_count(&self) -> usize {
        self.c2s
            .iter()
            .chain(&self.s2c)
            .map(BsgsPlan::diagonal_count)
            .sum()
    }
}

/// How far above q_{l-1} CoeffsToSlots' intermediate outputs are kept (2^4; see `bootstrap_timed`).
const C2S_HEADROOM: f64 = 16.0;

/// CoeffsToSlots' output scale over q_{l-1}: at 2 q_l EvalMod doubles its powers and double angles by
/// halving the scale label instead of a pass over the limbs (`EvalModPoly::eval`; 11 passes a
/// bootstrap at BOOT_N16_L14).
const EVALMOD_INPUT_RATIO: f64 = 2.0;

/// Seconds spent in each phase of one bootstrap, in order.
pub type PhaseTimes = Vec<(&'static str, f64)>;

/// The server side: evaluates bootstrapping (and holds the evaluator for everything else).
#[derive(Debug)]
pub struct Bootstrapper {
    circuit: BootstrapCircuit,
    eval: Evaluator,
    encoder: Encoder,
    to_sparse: SparseSwitchKey,
    from_sparse: SwitchingKey,
    encapsulation_ring: RingContext,
}

impl Bootstrapper {
    pub fn new(circuit: BootstrapCircuit, keys: BootstrappingKeys) -> Result<Self, RuntimeError> {
        let params = circuit.params.clone();
        let encapsulation_ring = keys::encapsulation_ring(&params, keys.to_sparse.prime)?;
        let BootstrappingKeys {
            eval,
            to_sparse,
            from_sparse,
        } = keys;
        Ok(Self {
            eval: Evaluator::new(&params, eval)?,
            encoder: Encoder::new(&params),
            circuit,
            to_sparse,
            from_sparse,
            encapsulation_ring,
        })
    }

    pub fn circuit(&self) -> &BootstrapCircuit {
        &self.circuit
    }

    /// The keys back (the evaluator's and the two encapsulation keys), for a server that keeps some
    /// of them in its next bootstrapper (see `Evaluator::into_keys`).
    pub fn into_keys(self) -> BootstrappingKeys {
        BootstrappingKeys {
            eval: self.eval.into_keys(),
            to_sparse: self.to_sparse,
            from_sparse: self.from_sparse,
        }
    }

    /// The evaluator over the same keys, for the computation between bootstraps.
    pub fn evaluator(&self) -> &Evaluator {
        &self.eval
    }

    /// `plan` applied to `x`, plus its conjugate, rescaled once to `target`: the conjugation runs before
    /// the rescale, at the products' scale, where its key-switch noise is negligible (see the callers).
    fn apply_plus_conjugate(
        &self,
        plan: &BsgsPlan,
        x: &Ciphertext,
        target: f64,
    ) -> Result<Ciphertext, RuntimeError> {
        // In the extended basis (double hoisting): the conjugation's ModDowns and the rescale are one
        // ModDown + rescale of the sum.
        plan.apply_plus_conjugate(&self.eval, &self.encoder, x, target)
    }

    /// Refreshes `ct` (any level; its slot count must be the circuit's; values |m| <= 1 for the stated
    /// precision) into a ciphertext at `output_level()` with the default scale. With `real_slots` (all
    /// presets) and full packing the output holds the real parts of the slots only.
    pub fn bootstrap(&self, ct: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
        Ok(self.bootstrap_timed(ct)?.0)
    }

    /// `bootstrap` with another circuit over the same parameters (a sparse-slot one, whose rotations
    /// these keys hold), so that one key set serves every circuit a plan uses. `ct`'s slot count must
    /// be `circuit`'s.
    pub fn bootstrap_with(
        &self,
        circuit: &BootstrapCircuit,
        ct: &Ciphertext,
    ) -> Result<Ciphertext, RuntimeError> {
        let (ours, theirs) = (
            self.circuit.params.fingerprint(),
            circuit.params.fingerprint(),
        );
        if ours != theirs {
            return Err(RuntimeError::ForeignOperand {
                expected: ours,
                found: theirs,
            });
        }
        Ok(self.bootstrap_timed_with(circuit, ct)?.0)
    }

    /// Refreshes two real full-slot ciphertexts with one bootstrap; same output level and default
    /// scale as `bootstrap_with(circuit, a)` / `(circuit, b)`.
    ///
    /// The real parts of a and b are packed as one complex message z = Re a + i Re b (one conjugation
    /// at level 0: (a + i b) + conj(a - i b)), which CoeffsToSlots turns into its coefficient vector
    /// once; EvalMod runs on both halves of it (twice), SlotsToCoeffs once more on the complex result,
    /// and its last stage splits z into (z + conj z) / 2 and (z - conj z) / 2i with one conjugation
    /// before the rescale. Rotation keys: the circuit's own (`BootstrapCircuit::pair_rotations`).
    ///
    /// `circuit.can_pair()` must hold. a and b: any levels, the circuit's slot count, degree 1. Their
    /// scales need not be equal: if they differ, the operand at the higher level (a if both are at one
    /// level >= 1) is first brought to the other's scale exactly by a product with the constant 1 at
    /// scale q_1 * (ratio) and a rescale to level 0 (the constant's rounding is ~2^-40 relative); two
    /// level-0 operands with different scales are a `ScaleMismatch` error.
    pub fn bootstrap_pair_with(
        &self,
        circuit: &BootstrapCircuit,
        a: &Ciphertext,
        b: &Ciphertext,
    ) -> Result<(Ciphertext, Ciphertext), RuntimeError> {
        let (ours, theirs) = (
            self.circuit.params.fingerprint(),
            circuit.params.fingerprint(),
        );
        if ours != theirs {
            return Err(RuntimeError::ForeignOperand {
                expected: ours,
                found: theirs,
            });
        }
        let (a, b, _) = self.bootstrap_pair_timed_with(circuit, a, b)?;
        Ok((a, b))
    }

    /// `bootstrap_pair_with` on this bootstrapper's circuit, also returning the wall time of each phase
    /// (ModRaise, CoeffsToSlots, both EvalMods, SlotsToCoeffs), for the benchmark.
    pub fn bootstrap_pair_timed(
        &self,
        a: &Ciphertext,
        b: &Ciphertext,
    ) -> Result<(Ciphertext, Ciphertext, PhaseTimes), RuntimeError> {
        self.bootstrap_pair_timed_with(&self.circuit, a, b)
    }

    /// Both inputs at level 0 with one scale (see `bootstrap_pair_with`).
    fn pair_at_level_zero(
        &self,
        a: &Ciphertext,
        b: &Ciphertext,
    ) -> Result<(Ciphertext, Ciphertext), RuntimeError> {
        const OP: &str = "bootstrap_pair";
        if a.scale == b.scale {
            return Ok((self.eval.drop_level(a, 0)?, self.eval.drop_level(b, 0)?));
        }
        // Bring `from` to `to`'s scale at level 1 -> 0: a product with round(q_1 ratio) (an integer
        // ~2^40 times the ratio) and a rescale by q_1.
        let align = |from: &Ciphertext, to: f64| -> Result<Ciphertext, RuntimeError> {
            let one = self.eval.drop_level(from, 1)?;
            let q1 = self.circuit.params.q()[1] as f64;
            let mut x = self.eval.mul_const_with_scale(
                &one,
                Complex64::new(1.0, 0.0),
                q1 * to / from.scale,
            )?;
            self.eval.rescale_assign(&mut x)?;
            self.eval.set_scale(&mut x, to)?;
            Ok(x)
        };
        if a.level >= b.level && a.level >= 1 {
            Ok((align(a, b.scale)?, self.eval.drop_level(b, 0)?))
        } else if b.level >= 1 {
            Ok((self.eval.drop_level(a, 0)?, align(b, a.scale)?))
        } else {
            Err(RuntimeError::ScaleMismatch {
                op: OP,
                left_log2: a.scale.log2(),
                right_log2: b.scale.log2(),
            })
        }
    }

    /// `bootstrap_pair_with` without the parameter check, with the phase times.
    fn bootstrap_pair_timed_with(
        &self,
        circuit: &BootstrapCircuit,
        a: &Ciphertext,
        b: &Ciphertext,
    ) -> Result<(Ciphertext, Ciphertext, PhaseTimes), RuntimeError> {
        const OP: &str = "bootstrap_pair";
        let mut phases = Vec::with_capacity(5);
        let mut clock = std::time::Instant::now();
        let mut lap = |name: &'static str, next: &'static str, phases: &mut PhaseTimes| {
            phases.push((name, clock.elapsed().as_secs_f64()));
            clock = std::time::Instant::now();
            profile::set_phase(next);
        };
        profile::set_phase("mod_raise");
        let params = &circuit.params;
        let layout = circuit.layout;
        let Some(s2c_first) = circuit
            .s2c_pair_first
            .as_ref()
            .filter(|_| circuit.can_pair())
        else {
            return Err(RuntimeError::Unsupported {
                op: OP,
                what: "needs a full-slot real-slot circuit (BootstrapCircuit::can_pair)",
            });
        };
        for ct in [a, b] {
            if ct.slots != layout.slots {
                return Err(RuntimeError::SlotMismatch {
                    op: OP,
                    left: ct.slots,
                    right: layout.slots,
                });
            }
            if ct.degree() != 1 {
                return Err(RuntimeError::Degree {
                    op: OP,
                    degree: ct.degree(),
                });
            }
        }
        let (a0, b0) = self.pair_at_level_zero(a, b)?;
        // u = a + i b, v = a - i b; u + conj v = (a + conj a) + i (b + conj b) = 2 Re a + 2 i Re b: the
        // real-slot projection of both (as the single bootstrap's x + conj x) with one conjugation.
        let mut ib = b0;
        self.mul_by_i(&mut ib, false)?;
        let mut low = self.eval.add(&a0, &ib)?;
        let v = self.eval.sub(&a0, &ib)?;
        drop((a0, ib));
        let conj = profile::timed("conjugation (key switch)", 0, 1, || self.eval.conjugate(&v))?;
        drop(v);
        self.eval.add_assign(&mut low, &conj)?;
        drop(conj);
        let doubled = 2.0 * low.scale;
        self.eval.set_scale(&mut low, doubled)?;
        let input_scale = low.scale;
        let label = params.q()[0] as f64 * circuit.boot.k_range;
        let boost = circuit.scale_boost(label);
        let mut x = self.mod_raise(&low, boost)?;
        drop(low);
        self.eval.set_scale(&mut x, label * boost as f64)?;
        x.slots = layout.view();
        lap("mod_raise", "coeffs_to_slots", &mut phases);
        let c2s_stages = circuit.c2s.len();
        let mut halves: Option<(Ciphertext, Ciphertext)> = None;
        for (i, plan) in circuit.c2s.iter().enumerate() {
            let last = i + 1 == c2s_stages;
            let headroom = if last {
                EVALMOD_INPUT_RATIO
            } else {
                C2S_HEADROOM
            };
            let target = params.q()[x.level - 1] as f64 * headroom;
            if last {
                // x +- conj x before the last rescale (as the single bootstrap's x + conj x): Re w and
                // i Im w of the coefficient vector w (the factor 1/2 is in CoeffsToSlots).
                halves = Some(plan.apply_conjugate_split(&self.eval, &self.encoder, &x, target)?);
            } else {
                x = plan.apply(&self.eval, &self.encoder, &x, target)?;
            }
        }
        drop(x);
        let (re, mut im) = halves.ok_or(RuntimeError::Internal {
            what: "bootstrap circuit without CoeffsToSlots stages",
        })?;
        self.mul_by_i(&mut im, true)?;
        lap("coeffs_to_slots", "eval_mod_real", &mut phases);
        let re = circuit.evalmod.eval(&self.eval, &re)?;
        lap("eval_mod_real", "eval_mod_imag", &mut phases);
        let mut im = circuit.evalmod.eval(&self.eval, &im)?;
        self.mul_by_i(&mut im, false)?;
        let mut z = self.eval.add(&re, &im)?;
        drop((re, im));
        lap("eval_mod_imag", "slots_to_coeffs", &mut phases);
        let stages = circuit.s2c.len();
        let reference = params.default_scale();
        let output_scale = reference * reference / input_scale;
        let mut split: Option<(Ciphertext, Ciphertext)> = None;
        for (i, real_plan) in circuit.s2c.iter().enumerate() {
            let plan = if i == 0 { s2c_first } else { real_plan };
            // The single bootstrap's targets (`bootstrap_timed_with`).
            let remaining = stages - i;
            let target = s2c_stage_target(params, &z, remaining, output_scale);
            if remaining == 1 {
                // z = (A + i B) / 2 (the 1/2 is in `s2c_first`): z + conj z = A, z - conj z = i B, with
                // one conjugation before the rescale.
                split = Some(plan.apply_conjugate_split(&self.eval, &self.encoder, &z, target)?);
            } else {
                z = plan.apply(&self.eval, &self.encoder, &z, target)?;
            }
        }
        drop(z);
        let (mut out_a, mut out_b) = split.ok_or(RuntimeError::Internal {
            what: "bootstrap circuit without SlotsToCoeffs stages",
        })?;
        self.mul_by_i(&mut out_b, true)?;
        for out in [&mut out_a, &mut out_b] {
            self.eval.set_scale(out, reference)?;
            out.slots = layout.slots;
        }
        lap("slots_to_coeffs", "", &mut phases);
        Ok((out_a, out_b, phases))
    }

    /// `bootstrap`, also returning the wall time in seconds of each phase (ModRaise, CoeffsToSlots,
    /// EvalMod, SlotsToCoeffs) for profiling.
    pub fn bootstrap_timed(
        &self,
        ct: &Ciphertext,
    ) -> Result<(Ciphertext, PhaseTimes), RuntimeError> {
        self.bootstrap_timed_with(&self.circuit, ct)
    }

    /// `bootstrap_timed` with `circuit` (of this bootstrapper's parameters).
    fn bootstrap_timed_with(
        &self,
        circuit: &BootstrapCircuit,
        ct: &Ciphertext,
    ) -> Result<(Ciphertext, PhaseTimes), RuntimeError> {
        let mut phases = Vec::with_capacity(5);
        let mut clock = std::time::Instant::now();
        // Closes the running phase under `name` and names the next one for the profile.
        let mut lap = |name: &'static str, next: &'static str, phases: &mut PhaseTimes| {
            phases.push((name, clock.elapsed().as_secs_f64()));
            clock = std::time::Instant::now();
            profile::set_phase(next);
        };
        profile::set_phase("mod_raise");
        let params = &circuit.params;
        let layout = circuit.layout;
        if ct.slots != layout.slots {
            return Err(RuntimeError::SlotMismatch {
                op: "bootstrap",
                left: ct.slots,
                right: layout.slots,
            });
        }
        if ct.degree() != 1 {
            return Err(RuntimeError::Degree {
                op: "bootstrap",
                degree: ct.degree(),
            });
        }
        let mut low = self.eval.drop_level(ct, 0)?;
        if layout.is_full() && circuit.boot.real_slots {
            // The real-slot circuit rebuilds the coefficients from their first half, which is exact for
            // antisymmetric (real-slot) polynomials only: project onto the real parts first, at level 0 where
            // the conjugation is cheapest. x + conj(x) at twice the scale decodes to Re(x).
            let conj = profile::timed("conjugation (key switch)", 0, 1, || {
                self.eval.conjugate(&low)
            })?;
            self.eval.add_assign(&mut low, &conj)?;
            let doubled = 2.0 * low.scale;
            self.eval.set_scale(&mut low, doubled)?;
        }
        let input_scale = low.scale;
        // Decoded values become t / (q_0 K) (times gap after the trace) by relabelling the scale.
        let gap = circuit.gap();
        let label = params.q()[0] as f64 * circuit.boot.k_range * gap as f64;
        let boost = circuit.scale_boost(label);
        let rotations = circuit.trace_rotations();
        let mut x = if rotations.is_empty() {
            self.mod_raise(&low, boost)?
        } else {
            self.mod_raise_traced(&low, boost, &rotations)?
        };
        self.eval.set_scale(&mut x, label * boost as f64)?;
        x.slots = layout.view();
        lap("mod_raise", "coeffs_to_slots", &mut phases);
        let c2s_stages = circuit.c2s.len();
        // EvalMod runs on x + conj x unless both halves of a complex full packing need it.
        let real_half = !layout.is_full() || circuit.boot.real_slots;
        let mut c2s_out: Option<Ciphertext> = None;
        for (i, plan) in circuit.c2s.iter().enumerate() {
            let last = i + 1 == c2s_stages;
            // The intermediate outputs 2^C2S_HEADROOM_BITS above q_{l-1}: the next stage's baby
            // rotations add absolute key-switch noise (~2^18 per slot), which reaches m amplified by
            // q_0 K / Delta times the remaining DFT stages; the next diagonals' scale is as much lower
            // (2^56, still far above their rounding's share). The last stage delivers 2 q_{l-1} exactly
            // (EvalMod's scale management starts from it: at 2 q_l its doublings are relabellings of
            // the scale instead of integer products, `EvalModPoly::eval`).
            let headroom = if last {
                EVALMOD_INPUT_RATIO
            } else {
                C2S_HEADROOM
            };
            let target = params.q()[x.level - 1] as f64 * headroom;
            if last && real_half {
                // x + conj x before the last rescale, at the products' scale (~2^120): the
                // conjugation's noise is then nothing, while after the rescale (at 2^60) it reached m
                // as ~2^-20.7, the largest error of the bootstrap.
                c2s_out = Some(self.apply_plus_conjugate(plan, &x, target)?);
            } else {
                x = plan.apply(&self.eval, &self.encoder, &x, target)?;
            }
        }
        // Full packing of complex slots needs EvalMod on both halves of the coefficients; real slots need
        // the real half only (`dft::halve_constant_coefficient`), sparse packing holds both in one.
        let both_halves = layout.is_full() && !circuit.boot.real_slots;
        let evalmod_phase = if both_halves {
            "eval_mod_real"
        } else {
            "eval_mod"
        };
        lap("coeffs_to_slots", evalmod_phase, &mut phases);
        let y = if let Some(sum) = c2s_out {
            circuit.evalmod.eval(&self.eval, &sum)?
        } else if both_halves {
            let conj = profile::timed("conjugation (key switch)", x.level, 1, || {
                self.eval.conjugate(&x)
            })?;
            let re = self.eval.add(&x, &conj)?;
            let mut im = self.eval.sub(&x, &conj)?;
            self.mul_by_i(&mut im, true)?;
            let re = circuit.evalmod.eval(&self.eval, &re)?;
            lap("eval_mod_real", "eval_mod_imag", &mut phases);
            let mut im = circuit.evalmod.eval(&self.eval, &im)?;
            self.mul_by_i(&mut im, false)?;
            self.eval.add(&re, &im)?
        } else {
            let conj = profile::timed("conjugation (key switch)", x.level, 1, || {
                self.eval.conjugate(&x)
            })?;
            let y = self.eval.add(&x, &conj)?;
            circuit.evalmod.eval(&self.eval, &y)?
        };
        let name = if both_halves {
            "eval_mod_imag"
        } else {
            evalmod_phase
        };
        lap(name, "slots_to_coeffs", &mut phases);
        let mut z = y;
        let stages = circuit.s2c.len();
        let reference = params.default_scale();
        // The S2C factor assumed the reference scale; this final scale makes the label come out right.
        let output_scale = reference * reference / input_scale;
        for (i, plan) in circuit.s2c.iter().enumerate() {
            // The diagonals' scales multiply to output_scale * (the primes rescaled away) / the input scale;
            // giving every remaining stage the same share keeps each diagonal's rounding (relative
            // 1 / scale) equally small. With q_l as the targets instead, the first stage's diagonals ran at
            // 2^20 (EvalMod ends at 2^60 over 40-bit primes): 24.6 instead of 26.7 bits at N = 2^11.
            let remaining = stages - i;
            let target = s2c_stage_target(params, &z, remaining, output_scale);
            if remaining == 1 && layout.is_full() && circuit.boot.real_slots {
                // y + conj y before the last rescale, at the products' scale (~2^79), where the
                // conjugation's key-switch noise vanishes, and with one rescale rounding for the sum
                // (after the rescale both cost 2^-24 each at the output scale 2^40).
                z = self.apply_plus_conjugate(plan, &z, target)?;
            } else {
                z = plan.apply(&self.eval, &self.encoder, &z, target)?;
            }
        }
        self.eval.set_scale(&mut z, reference)?;
        z.slots = layout.slots;
        lap("slots_to_coeffs", "", &mut phases);
        Ok((z, phases))
    }

    /// `bootstrap_timed`, also returning the per-operation profile (key switches, encodings, products per
    /// phase and level, with their wall times).
    pub fn bootstrap_profiled(
        &self,
        ct: &Ciphertext,
    ) -> Result<(Ciphertext, PhaseTimes, Vec<profile::ProfileEntry>), RuntimeError> {
        profile::start();
        let result = self.bootstrap_timed(ct);
        let order: Vec<&str> = result
            .as_ref()
            .map(|(_, p)| p.iter().map(|(name, _)| *name).collect())
            .unwrap_or_default();
        let entries = profile::finish(&order);
        let (out, phases) = result?;
        Ok((out, phases, entries))
    }

    /// Encapsulation, ModRaise to the top level, multiplication by `boost` and the switch back to the
    /// dense secret. The raised ciphertext encrypts t = Delta m + q_0 I, whose size (< q_0 K) is far
    /// below Q_L, so multiplying by an exact integer is free and costs no level; the key switches that
    /// follow add absolute noise (the back-switch ~2^10 per coefficient, ~2^-22 of m at Delta = 2^40,
    /// as much as the input's encryption noise), which boost divides (`scale_boost`: to about the top
    /// prime, 2^6 at N = 2^16; C2S's first diagonals then need 2^60, not 2^66: no i128 encoding).
    fn mod_raise(&self, ct: &Ciphertext, boost: u64) -> Result<Ciphertext, RuntimeError> {
        let params = &self.circuit.params;
        let (mut r0, r1) = self.raise(ct, boost)?;
        let top = params.max_level();
        let (d0, d1) = profile::timed("back to the dense secret (key switch)", top, 1, || {
            let dec = decompose(params, &r1);
            switch_key(params, &dec, &self.from_sparse, None)
        });
        params.ring().add_assign(&mut r0, &d0);
        Ok(Ciphertext {
            polys: vec![r0, d1],
            level: top,
            scale: ct.scale,
            slots: ct.slots,
            fingerprint: ct.fingerprint,
        })
    }

    /// `mod_raise` followed by the trace over `rotations` (`trace`), the back-switch's output kept in the
    /// extended basis Q_L P for the trace's first rotation (as the trace keeps its running sum): the
    /// back-switch skips its ModDown of d_0 (P r_0 + d_0 stands for r_0 + ModDown(d_0)), and the first
    /// rotation, which now brings the sum's c_1 down like the later ones (`keyswitch::image_extended`),
    /// does without the two lifts of (c_0, c_1) to Q_L P. One ModDown and two lifts fewer a bootstrap,
    /// and one rounding fewer (the back-switch's is the trace's final ModDown's).
    fn mod_raise_traced(
        &self,
        ct: &Ciphertext,
        boost: u64,
        rotations: &[i64],
    ) -> Result<Ciphertext, RuntimeError> {
        use crate::ckks::keyswitch::{key_inner_product, lift_by_p, mod_down};
        let params = &self.circuit.params;
        let (r0, r1) = self.raise(ct, boost)?;
        let top = params.max_level();
        let keys = trace_keys(&self.eval, rotations, top)?;
        let (mut e0, e1) = profile::timed(
            "back to the dense secret (key switch, in Q_l P)",
            top,
            1,
            || {
                let dec = decompose(params, &r1);
                key_inner_product(params, &dec, &self.from_sparse, None)
            },
        );
        lift_by_p(params, &mut e0, &r0);
        drop((r0, r1));
        let (e0, e1) = trace_chain(&self.eval, &keys, top, e0, e1);
        let (c0, c1) = profile::timed("trace ModDown (Q_l P -> Q_l)", top, 2, || {
            rayon::join(|| mod_down(params, e0), || mod_down(params, e1))
        });
        Ok(Ciphertext {
            polys: vec![c0, c1],
            level: top,
            scale: ct.scale,
            slots: ct.slots,
            fingerprint: ct.fingerprint,
        })
    }

    /// Encapsulation, ModRaise to the top level and the multiplication by `boost` (`mod_raise`), under
    /// the sparse secret.
    fn raise(&self, ct: &Ciphertext, boost: u64) -> Result<(RnsPoly, RnsPoly), RuntimeError> {
        let params = &self.circuit.params;
        let (c0, c1) = profile::timed("encapsulation (key switch mod q_0 p')", 0, 1, || {
            self.to_sparse
                .switch(&self.encapsulation_ring, &ct.polys[0], &ct.polys[1])
        })?;
        let top = params.max_level();
        let raise = |p: &RnsPoly| -> RnsPoly {
            let plan = &params.ring().q_plans()[0];
            let mut coeff = p.limb(0).to_vec();
            plan.inverse(&mut coeff);
            let centred: Vec<i64> = coeff.iter().map(|&x| plan.modulus().center(x)).collect();
            let mut r = params.ring().from_signed(&centred, top + 1, 0);
            params.ring().to_ntt(&mut r);
            r
        };
        let (mut r0, mut r1) = profile::timed("ModRaise", top, 1, || (raise(&c0), raise(&c1)));
        if boost > 1 {
            let ring = params.ring();
            let residues: Vec<u64> = (0..=top)
                .map(|i| ring.modulus(top + 1, i).reduce_i64(boost as i64))
                .collect();
            ring.mul_rns_scalar_assign(&mut r0, &residues);
            ring.mul_rns_scalar_assign(&mut r1, &residues);
        }
        check_key_level("bootstrap", &self.from_sparse, top, || {
            "the switch back from the sparse secret".into()
        })?;
        Ok((r0, r1))
    }

    /// Multiplies by i (or -i) exactly: X^(N/2) evaluates to i in every slot, so no level is used.
    fn mul_by_i(&self, ct: &mut Ciphertext, negative: bool) -> Result<(), RuntimeError> {
        let ring = self.circuit.params.ring();
        let n = self.circuit.params.n();
        let mut mono = vec![0i64; n];
        mono[n / 2] = if negative { -1 } else { 1 };
        let mut unit = ring.from_signed(&mono, ct.level + 1, 0);
        ring.to_ntt(&mut unit);
        debug_assert!(ct.polys.iter().all(|p| p.form() == Form::Ntt));
        ct.polys.iter_mut().for_each(|p| ring.mul_assign(p, &unit));
        Ok(())
    }
}

/// The scale SlotsToCoeffs' next stage delivers, with `remaining` stages left (this one included) and
/// `output_scale` wanted after the last: every remaining stage gets the same share of the product of
/// scales, so each diagonal's rounding (relative 1 / scale) is equally small.
fn s2c_stage_target(
    params: &Parameters,
    z: &Ciphertext,
    remaining: usize,
    output_scale: f64,
) -> f64 {
    if remaining == 1 {
        return output_scale;
    }
    let primes: f64 = (0..remaining)
        .map(|j| (params.q()[z.level - j] as f64).log2())
        .sum();
    let log_share = (output_scale.log2() + primes - z.scale.log2()) / remaining as f64;
    (log_share + z.scale.log2() - (params.q()[z.level] as f64).log2()).exp2()
}

/// The trace of the sparse packing (`Bootstrapper::trace`), on `eval`'s keys: x <- x + rot_k(x) for each
/// of `rotations` in turn, in the extended basis Q_l P (double hoisting applied to a chain). The first
/// image is a key switch of x's c_1 without its ModDown; every later one brings only the running sum's
/// c_1 down for its own key switch (`keyswitch::image_extended`) and leaves its output in Q_l P; one
/// ModDown of both halves ends the chain. For the 6 top-level rotations of 2^9 slots at N = 2^16: 7
/// ModDowns instead of 12 (`eval.rotate` + add, the session 7 chain). The error is the chain's (the
/// ModDown roundings are a few units each, at the raised ciphertext's scale ~2^56).
pub fn trace_extended(
    eval: &Evaluator,
    rotations: &[i64],
    x: Ciphertext,
) -> Result<Ciphertext, RuntimeError> {
    use crate::ckks::keyswitch::{hoisted_image_extended, lift_to_extended, mod_down};
    const OP: &str = "bootstrap trace";
    if rotations.is_empty() {
        return Ok(x);
    }
    let params = eval.params();
    let ring = params.ring();
    let level = x.level;
    if x.degree() != 1 {
        return Err(RuntimeError::Degree {
            op: OP,
            degree: x.degree(),
        });
    }
    let keys = trace_keys(eval, rotations, level)?;
    let (e0, e1) = profile::timed(
        "trace rotation (double-hoisted: in Q_l P)",
        level,
        1,
        || {
            let (key, perm) = keys[0];
            let lifted = (
                lift_to_extended(params, &x.polys[0]),
                lift_to_extended(params, &x.polys[1]),
            );
            let dec = decompose(params, &x.polys[1]);
            let (d0, d1) = hoisted_image_extended(params, &lifted.0, &dec, key, perm);
            let (mut e0, mut e1) = lifted;
            ring.add_assign(&mut e0, &d0);
            ring.add_assign(&mut e1, &d1);
            crate::ring::scratch::give(d0.into_data());
            crate::ring::scratch::give(d1.into_data());
            (e0, e1)
        },
    );
    let (e0, e1) = trace_chain(eval, &keys[1..], level, e0, e1);
    let (r0, r1) = profile::timed("trace ModDown (Q_l P -> Q_l)", level, 2, || {
        rayon::join(|| mod_down(params, e0), || mod_down(params, e1))
    });
    Ok(Ciphertext {
        polys: vec![r0, r1],
        ..x
    })
}

/// The trace's rotation keys (and their NTT permutations) for `rotations`, checked to serve `level`.
fn trace_keys<'e>(
    eval: &'e Evaluator,
    rotations: &[i64],
    level: usize,
) -> Result<Vec<(&'e SwitchingKey, &'e [u32])>, RuntimeError> {
    use crate::ring::automorphism::galois_element_for_rotation;
    const OP: &str = "bootstrap trace";
    let params = eval.params();
    rotations
        .iter()
        .map(|&k| {
            let g = galois_element_for_rotation(k, params.n());
            let (key, perm) = eval
                .galois_key(g)
                .ok_or_else(|| RuntimeError::MissingGaloisKey {
                    op: OP,
                    what: format!("rotation by {k}"),
                })?;
            check_key_level(OP, key, level, || format!("rotation by {k}"))?;
            Ok((key, perm))
        })
        .collect()
}

/// x <- x + rot(x) for each of `keys` on (e0, e1) in the extended basis Q_l P (`level` = l): each image
/// brings only the running sum's c_1 down for its key switch (`keyswitch::image_extended`); the sum
/// stays in Q_l P.
fn trace_chain(
    eval: &Evaluator,
    keys: &[(&SwitchingKey, &[u32])],
    level: usize,
    mut e0: RnsPoly,
    mut e1: RnsPoly,
) -> (RnsPoly, RnsPoly) {
    use crate::ckks::keyswitch::image_extended;
    let params = eval.params();
    let ring = params.ring();
    for &(key, perm) in keys {
        profile::timed(
            "trace rotation (double-hoisted: in Q_l P)",
            level,
            1,
            || {
                // e1 stays in the sum: the image's ModDown works on a (pooled) copy.
                let mut copy =
                    RnsPoly::pooled_uninit(params.n(), level + 1, params.p().len(), e1.form());
                copy.data_mut().copy_from_slice(e1.data());
                let (c0, c1) = image_extended(params, &e0, copy, key, perm);
                ring.add_assign(&mut e0, &c0);
                ring.add_assign(&mut e1, &c1);
                crate::ring::scratch::give(c0.into_data());
                crate::ring::scratch::give(c1.into_data());
            },
        );
    }
    (e0, e1)
}

/// Keys for the circuit plus `extra_rotations` for the computation, generated on the client. The
/// returned keys hold no secret.
pub fn generate_keys(
    circuit: &BootstrapCircuit,
    keygen: &mut crate::ckks::KeyGenerator,
    extra_rotations: &[i64],
    progress: bool,
) -> Result<BootstrappingKeys, RuntimeError> {
    let mut rotations = circuit.rotations();
    rotations.extend_from_slice(extra_rotations);
    let boot = &circuit.boot;
    BootstrapKeyGenerator::new(keygen)?.generate(
        &rotations,
        boot.ephemeral_hamming_weight,
        boot.ephemeral_prime_bits,
        progress,
    )
}

/// The precision of `got` against `want` in bits: -log2 of the mean absolute error.
pub fn precision_bits(got: &[Complex64], want: &[Complex64]) -> f64 {
    let n = got.len().min(want.len()).max(1);
    let mean: f64 = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).norm())
        .sum::<f64>()
        / n as f64;
    -mean.max(f64::MIN_POSITIVE).log2()
}

/// -log2 of the largest slot error |got - want| (the worst slot's precision; `precision_bits` is the
/// mean error's).
pub fn worst_slot_precision_bits(got: &[Complex64], want: &[Complex64]) -> f64 {
    let worst = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    -worst.max(f64::MIN_POSITIVE).log2()
}
