//! The bootstrapping circuits a plan uses, one per slot count, and the keys they need together.
//!
//! A plan bootstraps most values over its full slot count, but a value whose slots repeat every n
//! slots (the plan names n on the instruction: `CtOp::Bootstrap { slots: Some(n), .. }`) is, as a
//! plaintext, a polynomial in X^(N/2n): a sparse packing of n slots. The sparse circuit (trace, then
//! DFTs over 2n slots) refreshes it for less. Every circuit is built on the plan's own parameters
//! (the sparse presets `BOOT_N16_L10_S<k>` share BOOT_N16_L10's chain), so one key set serves all:
//! the union of their rotation keys, each key once, at the highest level any circuit uses it.
//!
//! [`PlanBootstraps::bootstrap`] takes the plan's full-slot ciphertext, views it as n slots (the
//! ciphertext is unchanged: only its slot count label), bootstraps with the circuit of n slots and
//! labels the result with the full slot count again. The refreshed polynomial lies in the same
//! subring, so its full-slot decoding is the n refreshed slots replicated: the plan's layout.

use std::collections::BTreeMap;

use fhec_ir::plan::{CtOp, Plan};

use crate::bootstrap::keys::KeyLevels;
use crate::bootstrap::{BootstrapCircuit, BootstrapParams, Bootstrapper};
use crate::ckks::{Ciphertext, Parameters};
use crate::exec::client::bootstrap_preset_of;
use crate::exec::error::ExecError;

/// The slot counts `plan` bootstraps over (a bootstrap naming none: the plan's), each with its first
/// bootstrap's instruction index.
fn first_bootstrap_by_slots(plan: &Plan) -> BTreeMap<usize, usize> {
    let mut counts: BTreeMap<usize, usize> = BTreeMap::new();
    for (index, ins) in plan.instrs.iter().enumerate() {
        if matches!(ins.op, CtOp::Bootstrap { .. }) {
            let n = ins.op.bootstrap_slots().unwrap_or(plan.slots);
            counts.entry(n).or_insert(index);
        }
    }
    counts
}

/// The slot counts `plan` bootstraps over, ascending (the plan's own count for full-slot ones): one
/// circuit each, without building them (what a compile report needs to count their keys).
pub fn slot_counts_of(plan: &Plan) -> Vec<usize> {
    first_bootstrap_by_slots(plan).into_keys().collect()
}

/// Every bootstrapping circuit one plan uses, by slot count.
#[derive(Clone, Debug)]
pub struct PlanBootstraps {
    /// The plan's slot count (a bootstrap naming no slot count uses it).
    full_slots: usize,
    circuits: BTreeMap<usize, BootstrapCircuit>,
    /// The stretches of the plan in which the same circuits are in use (see [`CircuitPhase`]).
    phases: Vec<CircuitPhase>,
    /// A circuit moved out into the `Bootstrapper` (see [`PlanBootstraps::bootstrapper_circuit`]).
    moved: Option<usize>,
}

/// A stretch of the plan in which the same circuits are in use: each circuit is in use from its
/// first bootstrap to its last. A server reading its keys from a file holds only the current phase's
/// circuit keys (the bundled models: the conv blocks' full-slot refreshes, then the dense blocks'
/// sparse ones; two phases, each with one circuit's keys instead of both).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CircuitPhase {
    /// The slot counts of the circuits in use, ascending.
    pub slots: Vec<usize>,
    /// The instruction index of the phase's last bootstrap: instructions up to it (after the previous
    /// phase's last) run in this phase, and everything after the last phase's in the last.
    pub last_bootstrap: usize,
}

/// The phases of `plan` (empty when it does not bootstrap).
fn circuit_phases(plan: &Plan) -> Vec<CircuitPhase> {
    let slots_at: Vec<(usize, usize)> = plan
        .instrs
        .iter()
        .enumerate()
        .filter(|(_, ins)| matches!(ins.op, CtOp::Bootstrap { .. }))
        .map(|(i, ins)| (i, ins.op.bootstrap_slots().unwrap_or(plan.slots)))
        .collect();
    let mut span: BTreeMap<usize, (usize, usize)> = BTreeMap::new();
    for &(i, n) in &slots_at {
        let s = span.entry(n).or_insert((i, i));
        s.1 = i;
    }
    let mut phases: Vec<CircuitPhase> = Vec::new();
    for &(i, _) in &slots_at {
        let live: Vec<usize> = span
            .iter()
            .filter(|(_, &(first, last))| first <= i && i <= last)
            .map(|(&n, _)| n)
            .collect();
        match phases.last_mut() {
            Some(p) if p.slots == live => p.last_bootstrap = i,
            _ => phases.push(CircuitPhase {
                slots: live,
                last_bootstrap: i,
            }),
        }
    }
    phases
}

impl PlanBootstraps {
    /// The circuits of `plan`'s bootstraps (`None` if it has none), built on `params` (the plan's
    /// parameters) with the shape of the bootstrapping preset whose literal the plan names. Building a
    /// circuit at N = 2^16 takes ~0.5 s (sparse) to ~5 s (full: the DFT matrices).
    pub fn new(plan: &Plan, params: &Parameters) -> Result<Option<Self>, ExecError> {
        Self::with_prebuilt(plan, params, Vec::new())
    }

    /// [`PlanBootstraps::new`], taking the circuits of `prebuilt` whose slot count and parameters
    /// match instead of building them again (a compiler that built the full circuit beside the
    /// compile).
    pub fn with_prebuilt(
        plan: &Plan,
        params: &Parameters,
        mut prebuilt: Vec<BootstrapCircuit>,
    ) -> Result<Option<Self>, ExecError> {
        let counts = first_bootstrap_by_slots(plan);
        let Some(&first) = counts.values().min() else {
            return Ok(None);
        };
        let preset = bootstrap_preset_of(&plan.params).ok_or(ExecError::BootstrapUnsupported {
            index: first,
            node: ": the plan's parameters are no bootstrapping preset".into(),
        })?;
        let mut circuits = BTreeMap::new();
        let mut output_level = None;
        for (&n, &index) in &counts {
            if !n.is_power_of_two() || n > plan.slots {
                return Err(ExecError::Malformed {
                    index,
                    op: "bootstrap",
                    what: format!(
                        "a bootstrap over {n} slots in a plan of {} slots (a power of two of at most \
                         the plan's slots is needed)",
                        plan.slots
                    ),
                });
            }
            let boot = BootstrapParams {
                log_slots: n.trailing_zeros(),
                ..preset.boot.clone()
            };
            let ready = prebuilt.iter().position(|c| {
                c.boot_params() == &boot && c.params().fingerprint() == params.fingerprint()
            });
            let circuit = match ready {
                Some(k) => prebuilt.swap_remove(k),
                None => BootstrapCircuit::new(params, &boot)?,
            };
            // Every circuit must return at the level the plan was scheduled for.
            let level = circuit.output_level();
            if *output_level.get_or_insert(level) != level
                || plan
                    .bootstrap
                    .as_ref()
                    .is_some_and(|s| s.output_level as usize != level)
            {
                return Err(ExecError::BootstrapUnsupported {
                    index,
                    node: format!(
                        ": the circuit for {n} slots ends at level {level}, not at the plan's \
                         bootstrap output level"
                    ),
                });
            }
            circuits.insert(n, circuit);
        }
        Ok(Some(Self {
            full_slots: plan.slots,
            circuits,
            phases: circuit_phases(plan),
            moved: None,
        }))
    }

    /// The phases of the plan, in plan order (one when every circuit is in use across all of them).
    pub fn phases(&self) -> &[CircuitPhase] {
        &self.phases
    }

    /// The phase instruction `index` runs in: the first whose last bootstrap is at or after it.
    pub fn phase_at(&self, index: usize) -> usize {
        self.phases
            .iter()
            .position(|p| p.last_bootstrap >= index)
            .unwrap_or(self.phases.len().saturating_sub(1))
    }

    /// The left rotations the circuits of `phase` need, sorted, each once.
    pub fn phase_rotations(&self, phase: usize) -> Vec<i64> {
        let slots = self
            .phases
            .get(phase)
            .map_or(&[][..], |p| p.slots.as_slice());
        self.rotations_of(slots)
    }

    /// The levels the circuits of `phase` use their keys at, merged.
    pub fn phase_key_levels(&self, phase: usize) -> KeyLevels {
        let mut levels = KeyLevels::default();
        for n in self
            .phases
            .get(phase)
            .map_or(&[][..], |p| p.slots.as_slice())
        {
            if let Some(c) = self.circuits.get(n) {
                levels.merge(&c.key_levels());
            }
        }
        levels
    }

    /// The left rotations every phase's circuits need (the keys a server on a key file holds for the
    /// whole run), sorted.
    pub fn resident_rotations(&self) -> Vec<i64> {
        let mut common = self.phase_rotations(0);
        for p in 1..self.phases.len() {
            let theirs = self.phase_rotations(p);
            common.retain(|k| theirs.binary_search(k).is_ok());
        }
        common
    }

    fn rotations_of(&self, slots: &[usize]) -> Vec<i64> {
        let mut v: Vec<i64> = slots
            .iter()
            .filter_map(|n| self.circuits.get(n))
            .flat_map(BootstrapCircuit::rotations)
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// The circuit to build a `Bootstrapper` with. Every bootstrap runs the circuit of its slot count
    /// through `Bootstrapper::bootstrap_with`, so the bootstrapper's own circuit only sets its
    /// parameters: a plan with one circuit moves it into the bootstrapper (the full circuit's DFT
    /// diagonals, ~50 MiB at 2^16, are then held once), a plan with several gives it a copy of the
    /// smallest (a few MiB; the set keeps every circuit, as each phase's bootstrapper needs them).
    pub fn bootstrapper_circuit(&mut self) -> Option<BootstrapCircuit> {
        if self.circuits.len() == 1 {
            let (&n, _) = self.circuits.iter().next()?;
            self.moved = Some(n);
            return self.circuits.remove(&n);
        }
        self.smallest().cloned()
    }

    /// The circuit of the fewest slots.
    pub fn smallest(&self) -> Option<&BootstrapCircuit> {
        self.circuits.values().next()
    }

    /// The slot counts bootstrapped, ascending.
    pub fn slot_counts(&self) -> Vec<usize> {
        self.circuits.keys().copied().chain(self.moved).collect()
    }

    /// The circuit of `slots` slots (`None`: the plan's full count); `None` also after it moved into a
    /// bootstrapper ([`PlanBootstraps::bootstrapper_circuit`]).
    pub fn circuit(&self, slots: Option<usize>) -> Option<&BootstrapCircuit> {
        self.circuits.get(&slots.unwrap_or(self.full_slots))
    }

    /// The largest circuit (the full-slot one when the plan uses it): the one whose parameters the
    /// encapsulation keys are made for (every circuit shares them).
    pub fn primary(&self) -> Option<&BootstrapCircuit> {
        self.circuits.values().next_back()
    }

    /// The left rotations whose keys the circuits need together, sorted, each once (conjugation
    /// and relinearisation come on top, as for one circuit).
    pub fn rotations(&self) -> Vec<i64> {
        let all: Vec<usize> = self.circuits.keys().copied().collect();
        self.rotations_of(&all)
    }

    /// The levels the circuits use their keys at, merged: each key at the highest level any circuit
    /// uses it (so a key cut to that level serves them all).
    pub fn key_levels(&self) -> KeyLevels {
        let mut levels = KeyLevels::default();
        for c in self.circuits.values() {
            levels.merge(&c.key_levels());
        }
        levels
    }

    /// Refreshes `ct` (the plan's full-slot ciphertext) with the circuit of `slots` slots (`None`:
    /// full), on `boot`'s keys. A sparse bootstrap views `ct` as `slots` slots (the value must repeat
    /// with a period dividing it, which the plan verifier checks), and returns the result labelled
    /// with the full slot count again: the refreshed slots replicated.
    pub fn bootstrap(
        &self,
        boot: &Bootstrapper,
        ct: &Ciphertext,
        slots: Option<usize>,
    ) -> Result<Ciphertext, ExecError> {
        let n = slots.unwrap_or(self.full_slots);
        let own = (self.moved == Some(n)).then(|| boot.circuit());
        let circuit = self.circuits.get(&n).or(own).ok_or(ExecError::Inputs {
            what: format!(
                "no bootstrapping circuit for {n} slots was built for this plan (built: {:?})",
                self.slot_counts()
            ),
        })?;
        if ct.slots == n {
            return Ok(boot.bootstrap_with(circuit, ct)?);
        }
        let mut view = ct.clone();
        view.slots = n;
        let mut out = boot.bootstrap_with(circuit, &view)?;
        out.slots = ct.slots;
        Ok(out)
    }

    /// Refreshes `a` and `b` (the plan's full-slot ciphertexts) with one paired bootstrap of the
    /// full circuit (see [`BootstrapPairs`]): the same levels and scales as two `bootstrap` calls.
    pub fn bootstrap_pair(
        &self,
        boot: &Bootstrapper,
        a: &Ciphertext,
        b: &Ciphertext,
    ) -> Result<(Ciphertext, Ciphertext), ExecError> {
        let n = self.full_slots;
        let own = (self.moved == Some(n)).then(|| boot.circuit());
        let circuit = self.circuits.get(&n).or(own).ok_or(ExecError::Inputs {
            what: format!(
                "no full-slot bootstrapping circuit was built for this plan (built: {:?})",
                self.slot_counts()
            ),
        })?;
        Ok(boot.bootstrap_pair_with(circuit, a, b)?)
    }
}

/// Independent full-slot bootstraps the executor runs two at a time (`Bootstrapper`'s paired
/// bootstrap: two real ciphertexts as one complex message, one CoeffsToSlots and SlotsToCoeffs for
/// both). Found once per plan, greedily, earliest first: a bootstrap pairs with the first later one
/// of the same circuit that it does not depend on, in the same circuit phase, whose input has the
/// same plan scale (two level-0 inputs of different labels cannot be brought together exactly: a
/// relabelling would change one message by their ratio) or is above level 0 (the paired bootstrap
/// then aligns it with a product by one and a rescale).
#[derive(Clone, Debug, Default)]
pub(crate) struct BootstrapPairs {
    /// Per instruction, the later bootstrap it runs with (set on the pair's first, the lead).
    partner: Vec<Option<usize>>,
    /// Per instruction, whether it is a pair's second (computed by its lead, never scheduled alone).
    second: Vec<bool>,
    /// The pairs, in plan order of their leads.
    pub pairs: Vec<(usize, usize)>,
    /// Plan labels lowered for a pair (instruction -> log2 shift, negative): the cone of the
    /// higher-labelled of two level-0 inputs, relabelled down onto the other's scale.
    pub shifts: std::collections::HashMap<usize, f64>,
}

impl BootstrapPairs {
    /// No pairs (pairing off, or a plan without any).
    pub fn none(n: usize) -> Self {
        Self {
            partner: vec![None; n],
            second: vec![false; n],
            pairs: Vec::new(),
            shifts: std::collections::HashMap::new(),
        }
    }

    /// The pairs of `plan` whose bootstraps `set` can pair, with `deps` the instructions each waits
    /// for (`Dataflow::deps`, all earlier). None unless `single_assignment` (pairing runs the
    /// second's cone before the first: out of order).
    pub fn find(
        plan: &Plan,
        set: &PlanBootstraps,
        deps: &[Vec<usize>],
        single_assignment: bool,
    ) -> Self {
        let n = plan.instrs.len();
        let mut out = Self::none(n);
        if !single_assignment || deps.len() != n {
            return out;
        }
        let def: std::collections::HashMap<fhec_ir::plan::CtId, usize> = plan
            .instrs
            .iter()
            .enumerate()
            .map(|(i, ins)| (ins.out, i))
            .collect();
        let readers = reader_counts(plan);
        // Per candidate: (index, slot count, the input's plan level and log-scale).
        let candidates: Vec<(usize, usize, u32, f64)> = plan
            .instrs
            .iter()
            .enumerate()
            .filter_map(|(i, ins)| match ins.op {
                CtOp::Bootstrap { x, slots } => {
                    let count = slots.unwrap_or(plan.slots);
                    let input = def.get(&x).map(|&d| &plan.instrs[d])?;
                    pairable(set, count).then_some((i, count, input.level, input.log_scale))
                }
                _ => None,
            })
            .collect();
        let mut taken = vec![false; candidates.len()];
        for (k, &(a, na, la, sa)) in candidates.iter().enumerate() {
            if taken[k] {
                continue;
            }
            for (m, &(b, nb, lb, sb)) in candidates.iter().enumerate().skip(k + 1) {
                if taken[m] || na != nb || set.phase_at(a) != set.phase_at(b) || in_cone(deps, b, a)
                {
                    continue;
                }
                // Two level-0 inputs of different labels: the higher one's label is lowered onto
                // the other's, if its cone allows (`relabel_cone`), else they do not pair.
                let mut shift = Vec::new();
                if sa != sb && la.max(lb) == 0 {
                    let (high, k) = if sa > sb { (a, sa - sb) } else { (b, sb - sa) };
                    let CtOp::Bootstrap { x, .. } = plan.instrs[high].op else {
                        continue;
                    };
                    if !relabel_cone(plan, &def, &readers, x, k, &mut shift) {
                        continue;
                    }
                    out.shifts.extend(shift.iter().map(|&i| (i, -k)));
                }
                taken[k] = true;
                taken[m] = true;
                out.partner[a] = Some(b);
                out.second[b] = true;
                out.pairs.push((a, b));
                break;
            }
        }
        out
    }

    /// The bootstrap instruction `index` runs with, if it leads a pair.
    pub fn partner(&self, index: usize) -> Option<usize> {
        self.partner.get(index).copied().flatten()
    }

    /// Whether `index` is a pair's second (its lead computes it).
    pub fn is_second(&self, index: usize) -> bool {
        self.second.get(index).copied().unwrap_or(false)
    }
}

/// Per value, its readers: operand slots, plan outputs and block markers.
fn reader_counts(plan: &Plan) -> std::collections::HashMap<fhec_ir::plan::CtId, usize> {
    let mut uses = std::collections::HashMap::new();
    for ins in &plan.instrs {
        for v in ins.op.operands() {
            *uses.entry(v).or_insert(0) += 1;
        }
    }
    for sig in plan
        .outputs
        .iter()
        .chain(plan.blocks.iter().map(|b| &b.tensor))
    {
        for c in &sig.cts {
            *uses.entry(c.value).or_insert(0) += 2;
        }
    }
    uses
}

/// A plaintext or constant factor is not encoded below 2^24 (the compiler's bound for the same fold).
const MIN_FACTOR_LOG_SCALE: f64 = 24.0;

/// The instructions whose label drops by `k` bits when `v`'s does without changing any message: `v`'s
/// cone of single-reader, scale-linear ops down to plaintext or constant products, whose factors are
/// then encoded `k` bits lower (the compiler's bootstrap-input fold, `scale_bootstrap_inputs`, done at
/// plan load: the bootstrap returns the message at the default scale whatever its input's label, so
/// nothing after it changes). False when some path ends elsewhere.
fn relabel_cone(
    plan: &Plan,
    def: &std::collections::HashMap<fhec_ir::plan::CtId, usize>,
    readers: &std::collections::HashMap<fhec_ir::plan::CtId, usize>,
    v: fhec_ir::plan::CtId,
    k: f64,
    out: &mut Vec<usize>,
) -> bool {
    let Some(&i) = def.get(&v) else {
        return false;
    };
    if readers.get(&v).copied().unwrap_or(0) != 1 {
        return false;
    }
    let mark = out.len();
    let ok = match plan.instrs[i].op {
        CtOp::MulPlain { pt_log_scale, .. } | CtOp::MulConst { pt_log_scale, .. } => {
            pt_log_scale - k >= MIN_FACTOR_LOG_SCALE
        }
        CtOp::MulCt { a, b } => {
            a != b
                && (relabel_cone(plan, def, readers, a, k, out) || {
                    out.truncate(mark);
                    relabel_cone(plan, def, readers, b, k, out)
                })
        }
        CtOp::Add { a, b } | CtOp::Sub { a, b } => {
            a != b
                && relabel_cone(plan, def, readers, a, k, out)
                && relabel_cone(plan, def, readers, b, k, out)
        }
        CtOp::Rescale { x }
        | CtOp::DropLevel { x, .. }
        | CtOp::Relinearize { x }
        | CtOp::Neg { x }
        | CtOp::Conjugate { x }
        | CtOp::AddConst { x, .. }
        | CtOp::AddPlain { x, .. }
        | CtOp::Rotate { x, hoist: None, .. } => relabel_cone(plan, def, readers, x, k, out),
        _ => false,
    };
    if ok {
        out.push(i);
    } else {
        out.truncate(mark);
    }
    ok
}

/// Whether the circuit of `n` slots takes two ciphertexts at once (full packing, real slots).
fn pairable(set: &PlanBootstraps, n: usize) -> bool {
    set.circuits
        .get(&n)
        .is_some_and(|c| n == set.full_slots && c.can_pair())
}

/// Whether instruction `target` is in the dependency cone of `from` (all deps are earlier).
fn in_cone(deps: &[Vec<usize>], from: usize, target: usize) -> bool {
    let mut seen = vec![false; from + 1];
    let mut stack = vec![from];
    while let Some(i) = stack.pop() {
        for &d in &deps[i] {
            if d == target {
                return true;
            }
            if d > target && d < seen.len() && !seen[d] {
                seen[d] = true;
                stack.push(d);
            }
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bootstrap::params::TEST_INSECURE_BOOT_N11;
    use crate::bootstrap::BootstrapPreset;
    use crate::ckks::{Decryptor, Encoder, Encryptor, KeyGenerator};
    use fhec_ir::ckks_params::AllowInsecure;
    use fhec_ir::plan::{CtId, Instr, PLAN_FORMAT_VERSION};

    /// A plan of TEST_INSECURE_BOOT_N11 whose only ops are an input, a full-slot bootstrap and a
    /// bootstrap over `sparse` slots (what `PlanBootstraps::new` reads of a plan).
    fn plan_with(sparse: usize) -> Plan {
        let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11).unwrap();
        let ins = |out: u32, op: CtOp| Instr {
            out: CtId(out),
            op,
            level: 0,
            log_scale: 40.0,
            node: None,
            free_after: Vec::new(),
        };
        Plan {
            format_version: PLAN_FORMAT_VERSION,
            model_name: "sparse bootstraps".into(),
            model_fingerprint: "0".into(),
            source_model: None,
            slots: 1 << preset.literal.log_slots,
            bootstrap: Some(preset.plan_spec()),
            params: preset.literal,
            inputs: Vec::new(),
            outputs: Vec::new(),
            constants: Vec::new(),
            instrs: vec![
                ins(0, CtOp::Input { input: 0, ct: 0 }),
                ins(1, CtOp::bootstrap(CtId(0))),
                ins(2, CtOp::bootstrap_over(CtId(0), Some(sparse))),
            ],
            rotations: Vec::new(),
            needs_conjugation: false,
            blocks: Vec::new(),
            domains: Vec::new(),
            nodes: Vec::new(),
        }
    }

    #[test]
    fn a_sparse_bootstrap_refreshes_a_full_slot_ciphertext_of_short_period() {
        let plan = plan_with(16);
        let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
        let set = PlanBootstraps::new(&plan, &params).unwrap().unwrap();
        assert_eq!(set.slot_counts(), vec![16, 1024]);
        let full = set.circuit(None).unwrap();
        let sparse = set.circuit(Some(16)).unwrap();
        // One key set for both circuits: the union of their rotations, each once.
        let union = set.rotations();
        for k in full.rotations().iter().chain(&sparse.rotations()) {
            assert!(union.contains(k), "rotation {k} missing from the union");
        }
        assert!(union.windows(2).all(|w| w[0] < w[1]));
        let levels = set.key_levels();
        for (g, &l) in &sparse.key_levels().rotations {
            assert!(levels.rotations[g] >= l);
        }

        let mut keygen = KeyGenerator::new(&params).unwrap();
        let pk = keygen.public_key();
        let primary = set.primary().unwrap().clone();
        assert_eq!(primary.layout().slots, 1024);
        let keys = crate::bootstrap::generate_keys(&primary, &mut keygen, &union, false).unwrap();
        let boot = Bootstrapper::new(primary, keys).unwrap();
        let encoder = Encoder::new(&params);
        let mut enc = Encryptor::new(&params, pk).unwrap();
        let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
        // A full-slot vector repeating every 8 slots (a dense layer's output), |m| <= 1.
        let block = [0.9, -0.7, 0.31, 0.0, -0.05, 0.62, -1.0, 0.44];
        let x: Vec<f64> = (0..1024).map(|s| block[s % 8]).collect();
        let pt = encoder
            .encode_real(&x, 1024, 0, params.default_scale())
            .unwrap();
        let ct = enc.encrypt(&pt).unwrap();
        for slots in [Some(16), None] {
            let out = set.bootstrap(&boot, &ct, slots).unwrap();
            assert_eq!(out.slots, 1024, "the plan's full-slot view comes back");
            assert_eq!(
                out.level(),
                plan.bootstrap.as_ref().unwrap().output_level as usize
            );
            let got = encoder.decode_real(&dec.decrypt(&out).unwrap()).unwrap();
            let err = got
                .iter()
                .zip(&x)
                .map(|(g, w)| (g - w).abs())
                .fold(0.0, f64::max);
            // The bootstraps reach ~26-27 bits mean at N = 2^11 (docs/bootstrapping.md); the
            // largest of 1024 slot errors stays below 2^-20.
            assert!(err < 2f64.powi(-20), "{slots:?}: max error {err:e}");
        }
        // A slot count the plan does not use has no circuit.
        assert!(set.bootstrap(&boot, &ct, Some(32)).is_err());
    }

    #[test]
    fn a_slot_count_that_is_no_power_of_two_is_refused() {
        let plan = plan_with(24);
        let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
        assert!(matches!(
            PlanBootstraps::new(&plan, &params),
            Err(ExecError::Malformed { index: 2, .. })
        ));
    }
}
