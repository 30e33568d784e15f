//! The client side of a plan: key generation (only the keys the plan uses), input packing and encryption
//! with the public key, and decryption of outputs and block markers with the secret key.

use std::collections::BTreeMap;

use fhec_ir::plan::simulate::{decode_runs, encode_layout};
use fhec_ir::plan::{CtOp, Plan, TensorSignature};
use indicatif::ProgressBar;
use num_complex::Complex64;

use fhec_ir::ckks_params::CkksParamsLiteral;
use fhec_ir::plan::BootstrapSpec;

use crate::bootstrap::keys::KeyLevels;
use crate::bootstrap::{
    BootstrapCircuit, BootstrapKeyGenerator, BootstrapPreset, BootstrappingKeys, SparseSwitchKey,
};
use crate::ckks::{
    Ciphertext, Decryptor, Encoder, Encryptor, EvaluationKeys, KeyGenerator, Parameters, PublicKey,
    SecretKey, SwitchingKey,
};
use crate::exec::bootstraps::PlanBootstraps;
use crate::exec::error::ExecError;
use crate::exec::files::EvalKey;
use crate::ring::automorphism::{galois_element_for_conjugation, galois_element_for_rotation};

/// The three key sets of one plan.
#[derive(Debug)]
pub struct PlanKeys {
    pub secret: SecretKey,
    pub public: PublicKey,
    pub eval: EvaluationKeys,
    /// The sparse-secret encapsulation keys, when the plan bootstraps (server side, with `eval`).
    pub bootstrap: Option<EncapsulationKeys>,
}

/// The two keys bootstrapping needs besides the evaluation keys (they hold no secret).
#[derive(Clone, Debug, PartialEq)]
pub struct EncapsulationKeys {
    pub(crate) to_sparse: SparseSwitchKey,
    pub(crate) from_sparse: SwitchingKey,
}

impl EncapsulationKeys {
    /// The CKKS file of these keys (kind tag, parameter fingerprint, checksum; see `ckks::serial`).
    pub fn to_bytes(&self, params: &Parameters) -> Vec<u8> {
        crate::ckks::serial::encapsulation_keys_to_bytes(params, &self.to_sparse, &self.from_sparse)
    }

    pub fn from_bytes(
        params: &Parameters,
        bytes: &[u8],
    ) -> Result<Self, crate::error::RuntimeError> {
        let (to_sparse, from_sparse) =
            crate::ckks::serial::encapsulation_keys_from_bytes(params, bytes)?;
        Ok(Self {
            to_sparse,
            from_sparse,
        })
    }

    /// Memory of the switch back from the sparse secret (a full switching key; the switch to it is
    /// two limbs and not counted, as in `KeyCounts::bytes`).
    pub fn switch_back_bytes(&self) -> u64 {
        self.from_sparse.size_bytes() as u64
    }

    /// Joins these with the evaluation keys into the keys a `Bootstrapper` takes.
    pub(crate) fn join(self, eval: EvaluationKeys) -> BootstrappingKeys {
        BootstrappingKeys {
            eval,
            to_sparse: self.to_sparse,
            from_sparse: self.from_sparse,
        }
    }

    /// The inverse of [`EncapsulationKeys::join`].
    pub(crate) fn split(keys: BootstrappingKeys) -> (EvaluationKeys, Self) {
        let BootstrappingKeys {
            eval,
            to_sparse,
            from_sparse,
        } = keys;
        (
            eval,
            Self {
                to_sparse,
                from_sparse,
            },
        )
    }
}

/// Switching keys by file tag (`files::RELINEARIZATION_TAG` or a Galois element), as a server moves
/// them between key sets.
pub(crate) mod key_set {
    use std::collections::BTreeMap;

    use crate::ckks::{EvaluationKeys, Parameters, SwitchingKey};
    use crate::exec::files::RELINEARIZATION_TAG;

    /// No keys, under `params`.
    pub fn empty(params: &Parameters) -> EvaluationKeys {
        EvaluationKeys {
            fingerprint: params.fingerprint(),
            relin: None,
            galois: BTreeMap::new(),
        }
    }

    /// Removes and returns the key with this tag.
    pub fn take(keys: &mut EvaluationKeys, tag: u64) -> Option<SwitchingKey> {
        if tag == RELINEARIZATION_TAG {
            keys.relin.take()
        } else {
            keys.galois.remove(&tag)
        }
    }

    /// Adds (or replaces) the key with this tag.
    pub fn insert(keys: &mut EvaluationKeys, tag: u64, key: SwitchingKey) {
        if tag == RELINEARIZATION_TAG {
            keys.relin = Some(key);
        } else {
            keys.galois.insert(tag, key);
        }
    }

    /// Moves every key of `from` into `keys`.
    pub fn extend(keys: &mut EvaluationKeys, from: EvaluationKeys) {
        if let Some(r) = from.relin {
            keys.relin = Some(r);
        }
        keys.galois.extend(from.galois);
    }
}

/// The bootstrapping preset whose CKKS literal is `literal`: a plan names its preset by its parameters
/// (each preset's chain is built for its circuit, so the literal determines the circuit).
pub fn bootstrap_preset_of(literal: &CkksParamsLiteral) -> Option<BootstrapPreset> {
    crate::bootstrap::params::BASE_PRESETS
        .iter()
        .filter_map(|n| BootstrapPreset::named(n).ok())
        .find(|p| &p.literal == literal)
}

/// What a compiler needs to target the bootstrapping preset `name`: its CKKS literal and what its
/// bootstrap gives (output level `compute_levels`, which the circuit's depth leaves by construction of
/// the preset's chain, tested for every preset; inputs at any level, |m| <= 1, as
/// `Bootstrapper::bootstrap` states). Cheap: the circuit itself is not built. The caller checks the
/// literal's security.
pub fn bootstrap_declaration(name: &str) -> Result<(CkksParamsLiteral, BootstrapSpec), ExecError> {
    let preset = BootstrapPreset::named(name)?;
    let spec = preset.plan_spec();
    Ok((preset.literal, spec))
}

/// The switching keys the bootstrapping circuit of a preset uses, each with the highest ciphertext
/// level the circuit uses it at (`BootstrapCircuit::key_levels`, by rotation step instead of Galois
/// element): what a compile report needs to count the keys as a plan's keygen makes them.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CircuitKeyLevels {
    pub rotations: Vec<(i64, usize)>,
    pub conjugation: usize,
    pub relinearization: usize,
}

/// [`CircuitKeyLevels`] of preset `name`. Builds the circuit's DFT matrices: about 1.5 s at N = 2^16.
pub fn bootstrap_key_levels(name: &str) -> Result<CircuitKeyLevels, ExecError> {
    Ok(circuit_key_levels(&bootstrap_circuit(name)?))
}

/// The full-slot bootstrapping circuit of preset `name`, on the preset's parameters (which a plan for
/// the preset has; [`crate::exec::bootstraps::PlanBootstraps::with_prebuilt`] takes it).
pub fn bootstrap_circuit(name: &str) -> Result<BootstrapCircuit, ExecError> {
    let preset = BootstrapPreset::named(name)?;
    let params = Parameters::new(
        &preset.literal,
        fhec_ir::ckks_params::AllowInsecure::YesForTestsOnly,
    )?;
    Ok(BootstrapCircuit::new(&params, &preset.boot)?)
}

/// [`CircuitKeyLevels`] of every circuit of `set` (one per slot count the plan bootstraps over):
/// what a compile report merges to count the keys as the plan's keygen makes them.
pub fn plan_circuit_key_levels(set: &PlanBootstraps) -> Vec<CircuitKeyLevels> {
    set.slot_counts()
        .into_iter()
        .filter_map(|n| set.circuit(Some(n)))
        .map(circuit_key_levels)
        .collect()
}

/// [`CircuitKeyLevels`] of a built circuit.
pub fn circuit_key_levels(circuit: &BootstrapCircuit) -> CircuitKeyLevels {
    let levels = circuit.key_levels();
    let n = circuit.params().n();
    CircuitKeyLevels {
        rotations: circuit
            .rotations()
            .into_iter()
            .filter_map(|k| {
                let level = levels.rotations.get(&galois_element_for_rotation(k, n))?;
                Some((k, *level))
            })
            .collect(),
        conjugation: levels.conjugation,
        relinearization: levels.relinearization,
    }
}

/// Whether the plan multiplies ciphertexts (and so needs the relinearisation key).
pub fn needs_relinearization(plan: &Plan) -> bool {
    plan.instrs
        .iter()
        .any(|i| matches!(i.op, CtOp::Relinearize { .. } | CtOp::MulCt { .. }))
}

/// Every key `generate_keys` makes for a plan, by kind (for the keygen report and progress bars).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KeyCounts {
    /// Distinct rotation (Galois) keys, the plan's and the bootstrapping circuit's together.
    pub rotations: usize,
    /// Of those, the ones only the bootstrapping circuit needs.
    pub bootstrap_rotations: usize,
    pub conjugation: bool,
    pub relinearization: bool,
    /// The two sparse-secret encapsulation keys of a bootstrapping plan (0 or 2).
    pub encapsulation: usize,
    /// Memory the switching keys take (both halves expanded, as the server holds them).
    pub bytes: u64,
}

impl KeyCounts {
    /// All keys, the public key included.
    pub fn total(&self) -> u64 {
        1 + self.rotations as u64
            + u64::from(self.conjugation)
            + u64::from(self.relinearization)
            + self.encapsulation as u64
    }
}

/// What one plan's key generation makes. Keys the plan uses are level-truncated to the highest level
/// it uses them at (a rotation key at level l holds l + 1 of the q limbs and ceil((l + 1) / alpha)
/// digits); the bootstrapping circuit's keys at the circuit's levels. For a bootstrapping plan
/// `crate::bootstrap` makes conjugation, relinearisation and the encapsulation keys.
struct KeyPlan {
    /// Rotation Galois elements (the plan's and the circuits') with the level their key serves,
    /// without the identity and conjugation.
    rotations: Vec<(u64, usize)>,
    bootstrap_rotations: usize,
    /// The plan's bootstrapping circuits (by slot count), if it bootstraps.
    circuit: Option<PlanBootstraps>,
    /// Levels of the conjugation and relinearisation keys, if needed.
    conjugation: Option<usize>,
    relinearization: Option<usize>,
    bytes: u64,
}

/// The highest level the plan's own instructions use each key at (the bootstrapping circuits' uses
/// not included).
#[derive(Clone, Debug, Default)]
pub(crate) struct PlanKeyLevels {
    /// By Galois element.
    pub rotations: BTreeMap<u64, usize>,
    pub conjugation: Option<usize>,
    pub relinearization: Option<usize>,
}

fn raise(slot: &mut Option<usize>, level: usize) {
    *slot = Some(slot.map_or(level, |l| l.max(level)));
}

impl PlanKeyLevels {
    pub fn new(plan: &Plan, params: &Parameters) -> Self {
        let n = params.n();
        let top = params.max_level();
        let mut levels = Self::default();
        for ins in &plan.instrs {
            let level = (ins.level as usize).min(top);
            match ins.op {
                CtOp::Rotate { steps, .. } => {
                    let g = galois_element_for_rotation(steps, n);
                    let l = levels.rotations.entry(g).or_insert(level);
                    *l = (*l).max(level);
                }
                CtOp::Conjugate { .. } => raise(&mut levels.conjugation, level),
                CtOp::Relinearize { .. } | CtOp::MulCt { .. } => {
                    raise(&mut levels.relinearization, level)
                }
                _ => {}
            }
        }
        levels
    }
}

/// The level a server on a key file holds each key at, when the plan has several circuit phases
/// (`PlanBootstraps::phases`; otherwise every key stays as keygen made it, which is already each
/// user's highest level). The file holds each key once, at the highest level of all its users; held
/// for fewer of them, it is cut to theirs (`files::truncate_key`).
#[derive(Clone, Debug, Default)]
pub(crate) struct ServedLevels {
    /// A window key (a plan rotation some phase's circuits lack): the plan's own level.
    pub window: std::collections::HashMap<u64, usize>,
    /// Per phase, the engine's keys (file tags: Galois elements, `RELINEARIZATION_TAG`) at the
    /// highest level the phase's circuits or the plan use them at.
    pub phases: Vec<std::collections::HashMap<u64, usize>>,
}

impl ServedLevels {
    /// Empty (nothing cut) unless `set` has several phases.
    pub fn new(plan: &Plan, params: &Parameters, set: Option<&PlanBootstraps>) -> Self {
        let Some(set) = set.filter(|s| s.phases().len() > 1) else {
            return Self::default();
        };
        let own = PlanKeyLevels::new(plan, params);
        let conjugation = galois_element_for_conjugation(params.n());
        let phases = (0..set.phases().len())
            .map(|p| {
                let circuits = set.phase_key_levels(p);
                let mut m: std::collections::HashMap<u64, usize> = circuits
                    .rotations
                    .iter()
                    .map(|(&g, &l)| (g, l.max(own.rotations.get(&g).copied().unwrap_or(0))))
                    .collect();
                m.insert(
                    conjugation,
                    circuits.conjugation.max(own.conjugation.unwrap_or(0)),
                );
                m.insert(
                    crate::exec::files::RELINEARIZATION_TAG,
                    circuits
                        .relinearization
                        .max(own.relinearization.unwrap_or(0)),
                );
                m
            })
            .collect();
        Self {
            window: own.rotations.into_iter().collect(),
            phases,
        }
    }

    /// The level to hold key `tag` at in `phase` (`None`: as stored).
    pub fn in_phase(&self, phase: usize, tag: u64) -> Option<usize> {
        self.phases.get(phase).and_then(|m| m.get(&tag).copied())
    }

    /// The level to hold window key `g` at (`None`: as stored).
    pub fn in_window(&self, g: u64) -> Option<usize> {
        self.window.get(&g).copied()
    }
}

impl KeyPlan {
    fn new(plan: &Plan, params: &Parameters) -> Result<Self, ExecError> {
        Self::with_circuits(plan, params, PlanBootstraps::new(plan, params)?)
    }

    /// `circuits`: the plan's bootstrapping circuits (`PlanBootstraps::new(plan, params)`).
    fn with_circuits(
        plan: &Plan,
        params: &Parameters,
        circuits: Option<PlanBootstraps>,
    ) -> Result<Self, ExecError> {
        let n = params.n();
        let top = params.max_level();
        // Highest level each kind of key is used at by the plan's instructions.
        let own = PlanKeyLevels::new(plan, params);
        let mut rotation_level = own.rotations;
        let mut conjugation_level = own.conjugation;
        let mut relin_level = own.relinearization;
        let declared: std::collections::HashSet<u64> = plan
            .rotations
            .iter()
            .map(|&k| galois_element_for_rotation(k, n))
            .collect();
        // Every bootstrapping circuit the plan uses (one per slot count), their keys together.
        let circuit = circuits;
        let mut bootstrap_rotations = 0;
        if let Some(c) = &circuit {
            // The circuits' keys at the levels they use them (or the plan's, if higher): 4.98 ->
            // 4.82 GiB at BOOT_N16_L10 (`BootstrapCircuit::key_levels`); the compiler's count
            // (`fhec_compiler::cost::key_memory`) takes the same levels.
            let circuit_levels = c.key_levels();
            for (&g, &level) in &circuit_levels.rotations {
                match rotation_level.get_mut(&g) {
                    Some(l) => *l = (*l).max(level),
                    None => {
                        rotation_level.insert(g, level);
                        bootstrap_rotations += usize::from(!declared.contains(&g));
                    }
                }
            }
            raise(&mut conjugation_level, circuit_levels.conjugation);
            raise(&mut relin_level, circuit_levels.relinearization);
        }
        // Declared rotations nothing uses still get a (full) key, as the plan lists them.
        for &g in &declared {
            rotation_level.entry(g).or_insert(top);
        }
        if plan.needs_conjugation && conjugation_level.is_none() {
            conjugation_level = Some(top);
        }
        let conjugation_element = galois_element_for_conjugation(n);
        let rotations: Vec<(u64, usize)> = rotation_level
            .into_iter()
            .filter(|&(g, _)| g != 1 && g != conjugation_element)
            .collect();
        let key_bytes = |level: usize| Self::key_bytes_at(params, level);
        let mut bytes: u64 = rotations.iter().map(|&(_, l)| key_bytes(l)).sum();
        bytes += conjugation_level.map_or(0, key_bytes) + relin_level.map_or(0, key_bytes);
        if circuit.is_some() {
            // The switch back from the sparse secret is a full key.
            bytes += key_bytes(top);
        }
        Ok(Self {
            rotations,
            bootstrap_rotations,
            circuit,
            conjugation: conjugation_level,
            relinearization: relin_level,
            bytes,
        })
    }

    /// Memory of one switching key at `level` (both halves expanded, as the server holds it).
    fn key_bytes_at(params: &Parameters, level: usize) -> u64 {
        let q_len = level + 1;
        (q_len.div_ceil(params.alpha()) * 2 * (q_len + params.p().len()) * params.n() * 8) as u64
    }

    /// Memory of each rotation key as a server on a key file holds it for the plan: keygen's
    /// level, or the plan's own when `served` cuts it (a window key of a phased plan).
    fn rotation_sizes(
        &self,
        params: &Parameters,
        served: &ServedLevels,
    ) -> std::collections::HashMap<u64, u64> {
        self.rotations
            .iter()
            .map(|&(g, l)| {
                let held = served.in_window(g).map_or(l, |w| w.min(l));
                (g, Self::key_bytes_at(params, held))
            })
            .collect()
    }

    /// The level keygen makes the key with file tag `tag` at (`None`: not made).
    fn level_of(&self, params: &Parameters, tag: u64) -> Option<usize> {
        if tag == crate::exec::files::RELINEARIZATION_TAG {
            return self.relinearization;
        }
        if tag == galois_element_for_conjugation(params.n()) {
            return self.conjugation;
        }
        self.rotations
            .iter()
            .find(|&&(g, _)| g == tag)
            .map(|&(_, l)| l)
    }

    fn counts(&self) -> KeyCounts {
        KeyCounts {
            rotations: self.rotations.len(),
            bootstrap_rotations: self.bootstrap_rotations,
            conjugation: self.conjugation.is_some(),
            relinearization: self.relinearization.is_some(),
            encapsulation: if self.circuit.is_some() { 2 } else { 0 },
            bytes: self.bytes,
        }
    }
}

/// Memory the switching keys in `eval` hold (what `KeyCounts::bytes` estimates before generating them).
pub fn held_key_bytes(eval: &EvaluationKeys) -> u64 {
    eval.galois
        .values()
        .chain(eval.relin.as_ref())
        .map(|k| k.size_bytes() as u64)
        .sum()
}

/// What the server holds of the keys while it runs the plan from its key file
/// ([`crate::exec::PlanExecutor::from_key_file`]): the resident keys (the bootstrapping circuits'
/// rotations, conjugation, relinearisation, the switch back from the sparse secret), and each other
/// rotation key from its first to its last use in plan order.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KeyMemory {
    /// The resident keys of the largest circuit phase (`PlanBootstraps::phases`: the server holds one
    /// phase's circuit keys at a time; with one phase, every circuit's).
    pub resident_bytes: u64,
    /// The most bytes and keys of the plan's own rotation keys alive at once (in plan order; the
    /// parallel schedule holds a subset of that at any time).
    pub peak_window_bytes: u64,
    pub peak_window_keys: usize,
    /// The same window keys held for the whole run instead (what liveness saves).
    pub all_window_bytes: u64,
}

impl KeyMemory {
    pub fn peak_bytes(&self) -> u64 {
        self.resident_bytes + self.peak_window_bytes
    }
}

/// The server's key memory for `plan` (see [`KeyMemory`]).
pub fn key_memory(plan: &Plan, params: &Parameters) -> Result<KeyMemory, ExecError> {
    key_memory_with(plan, params, PlanBootstraps::new(plan, params)?)
}

/// [`key_memory`] with the plan's circuits already built (`PlanBootstraps::new(plan, params)`).
pub fn key_memory_with(
    plan: &Plan,
    params: &Parameters,
    circuits: Option<PlanBootstraps>,
) -> Result<KeyMemory, ExecError> {
    let key_plan = KeyPlan::with_circuits(plan, params, circuits)?;
    let n = params.n();
    let circuits = key_plan.circuit.as_ref();
    let resident = crate::exec::keywindow::resident_elements(params, circuits);
    let served = ServedLevels::new(plan, params, circuits);
    let sizes = key_plan.rotation_sizes(params, &served);
    // First and last instruction rotating with each window key; a hoisted rotation uses its key at its
    // group's leader, which computes the whole group (and is where the executor loads it).
    let flow = crate::exec::dataflow::Dataflow::new(plan);
    let mut leader: Vec<usize> = (0..plan.instrs.len()).collect();
    for (l, members) in flow.followers.iter().enumerate() {
        for &m in members {
            leader[m] = l;
        }
    }
    let mut span: BTreeMap<u64, (usize, usize)> = BTreeMap::new();
    for (i, ins) in plan.instrs.iter().enumerate() {
        if let CtOp::Rotate { steps, .. } = ins.op {
            let g = galois_element_for_rotation(steps, n);
            if g != 1 && !resident.contains(&g) {
                let at = leader[i];
                let s = span.entry(g).or_insert((at, at));
                s.0 = s.0.min(at);
                s.1 = s.1.max(at);
            }
        }
    }
    let mut memory = KeyMemory::default();
    // Size of each key as the server holds it (keygen's level-truncated key, or cut to the plan's
    // level: `ServedLevels`).
    let mut events: Vec<(usize, bool, u64)> = Vec::new();
    for &(g, _) in &key_plan.rotations {
        let bytes = sizes.get(&g).copied().unwrap_or(0);
        // Resident keys (the circuits') and declared ones nothing uses (never loaded) have no span.
        if let Some(&(first, last)) = span.get(&g) {
            memory.all_window_bytes += bytes;
            events.push((first, true, bytes));
            events.push((last, false, bytes));
        }
    }
    // The engine's keys in the largest phase (all circuits' when the plan has one phase): the
    // circuits' rotations, conjugation and relinearisation, each at the level the server holds it
    // at, plus the switch back. A window key some phase's circuits hold is counted in both (the
    // executor then uses the engine's instead of loading it): an upper bound.
    let phases = circuits.map_or(1, |c| c.phases().len().max(1));
    let largest_phase = (0..phases)
        .map(|p| {
            crate::exec::keywindow::phase_elements(params, circuits, p)
                .iter()
                .filter_map(|&tag| {
                    let made = key_plan.level_of(params, tag)?;
                    let held = served.in_phase(p, tag).map_or(made, |l| l.min(made));
                    Some(KeyPlan::key_bytes_at(params, held))
                })
                .sum::<u64>()
        })
        .max()
        .unwrap_or(0);
    let switch_back = key_plan
        .circuit
        .as_ref()
        .map_or(0, |_| KeyPlan::key_bytes_at(params, params.max_level()));
    memory.resident_bytes = largest_phase + switch_back;
    // Loads before drops at the same instruction (a key used once is alive during it).
    events.sort_by_key(|&(at, load, _)| (at, !load));
    let (mut bytes, mut keys) = (0u64, 0usize);
    for (_, load, b) in events {
        if load {
            bytes += b;
            keys += 1;
            memory.peak_window_bytes = memory.peak_window_bytes.max(bytes);
            memory.peak_window_keys = memory.peak_window_keys.max(keys);
        } else {
            bytes -= b;
            keys -= 1;
        }
    }
    Ok(memory)
}

/// The plan's own rotation keys the in-order run loads under a byte budget on the key window
/// (`ExecOptions::key_window_bytes`), predicted from the plan: what the executor's window does when it
/// runs the plan in order (loads before each instruction the keys of its hoist group it lacks, first
/// dropping, while over the budget, the loaded key whose next use is furthest; drops each key after
/// its last use). Key sizes are keygen's (level-truncated).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct WindowLoads {
    /// Key reads, first loads and reloads together.
    pub loads: usize,
    /// Keys dropped before their last use (each causes one reload).
    pub evictions: usize,
    pub peak_bytes: u64,
    pub peak_keys: usize,
}

/// See [`WindowLoads`]; `budget` None: no bound (loads = the number of window keys).
pub fn key_window_loads(
    plan: &Plan,
    params: &Parameters,
    budget: Option<u64>,
) -> Result<WindowLoads, ExecError> {
    key_window_loads_with(plan, params, PlanBootstraps::new(plan, params)?, budget)
}

/// [`key_window_loads`] with the plan's circuits already built (`PlanBootstraps::new(plan, params)`).
pub fn key_window_loads_with(
    plan: &Plan,
    params: &Parameters,
    circuits: Option<PlanBootstraps>,
    budget: Option<u64>,
) -> Result<WindowLoads, ExecError> {
    let key_plan = KeyPlan::with_circuits(plan, params, circuits)?;
    let resident = crate::exec::keywindow::resident_elements(params, key_plan.circuit.as_ref());
    let flow = crate::exec::dataflow::Dataflow::new(plan);
    let window = crate::exec::keywindow::WindowUses::new(plan, params, &flow, &resident);
    let served = ServedLevels::new(plan, params, key_plan.circuit.as_ref());
    let size = key_plan.rotation_sizes(params, &served);
    let bytes_of = |g: u64| size.get(&g).copied().unwrap_or(0);
    let mut loaded: std::collections::BTreeSet<u64> = std::collections::BTreeSet::new();
    let mut held = 0u64;
    let mut out = WindowLoads::default();
    // With several circuit phases, a window key the current phase's circuits hold is not loaded.
    let phased = key_plan.circuit.as_ref().filter(|c| c.phases().len() > 1);
    let phase_keys: Vec<std::collections::HashSet<u64>> = phased.map_or_else(Vec::new, |c| {
        (0..c.phases().len())
            .map(|p| crate::exec::keywindow::phase_elements(params, Some(c), p))
            .collect()
    });
    for (i, need) in window.needs.iter().enumerate() {
        let engine_keys = phased.and_then(|c| phase_keys.get(c.phase_at(i)));
        let wanted: Vec<u64> = need
            .iter()
            .copied()
            .filter(|g| !loaded.contains(g) && !engine_keys.is_some_and(|h| h.contains(g)))
            .collect();
        if !wanted.is_empty() {
            let incoming: u64 = wanted.iter().map(|&g| bytes_of(g)).sum();
            while budget.is_some_and(|b| held + incoming > b) {
                let Some(g) = window.victim(loaded.iter().copied(), &[i], i) else {
                    break;
                };
                loaded.remove(&g);
                held -= bytes_of(g);
                out.evictions += 1;
            }
            for g in wanted {
                loaded.insert(g);
                held += bytes_of(g);
                out.loads += 1;
            }
            out.peak_bytes = out.peak_bytes.max(held);
            out.peak_keys = out.peak_keys.max(loaded.len());
        }
        for &g in need {
            if window.next_use(g, i + 1) == usize::MAX && loaded.remove(&g) {
                held -= bytes_of(g);
            }
        }
    }
    Ok(out)
}

/// Memory of each rotation key as a server on a key file holds it for `plan`
/// ([`KeyPlan::rotation_sizes`]), by Galois element.
pub(crate) fn rotation_key_sizes(
    plan: &Plan,
    params: &Parameters,
    served: &ServedLevels,
) -> Result<std::collections::HashMap<u64, u64>, ExecError> {
    Ok(KeyPlan::new(plan, params)?.rotation_sizes(params, served))
}

/// Every key `generate_keys` makes for `plan`, by kind.
pub fn key_counts(plan: &Plan, params: &Parameters) -> Result<KeyCounts, ExecError> {
    Ok(KeyPlan::new(plan, params)?.counts())
}

/// The client's own keys of one key set (the evaluation keys went to the sink).
#[derive(Debug)]
pub struct ClientKeys {
    pub secret: SecretKey,
    pub public: PublicKey,
}

/// Generates a fresh secret key, the public key, and exactly the evaluation keys the plan uses: the
/// relinearisation key if it multiplies ciphertexts, one Galois key per rotation step, and the
/// conjugation key if it conjugates; for a bootstrapping plan also the circuit's rotation keys,
/// conjugation, relinearisation and the two encapsulation keys. Each evaluation key goes to `sink` as
/// soon as it is made (so a caller that writes and drops it holds one key at a time; the
/// encapsulation keys come last). `public` sees the public key before any evaluation key (a file
/// writer takes its key set id from it). `progress` advances once per key (`key_counts(..).total()`
/// in all).
pub fn generate_keys_with(
    plan: &Plan,
    params: &Parameters,
    progress: Option<&ProgressBar>,
    public: &mut dyn FnMut(&PublicKey) -> Result<(), ExecError>,
    sink: &mut dyn FnMut(EvalKey) -> Result<(), ExecError>,
) -> Result<ClientKeys, ExecError> {
    let key_plan = KeyPlan::new(plan, params)?;
    let tick = |k: u64| {
        if let Some(pb) = progress {
            pb.inc(k);
        }
    };
    let mut keygen = KeyGenerator::new(params)?;
    let public_key = keygen.public_key();
    public(&public_key)?;
    tick(1);
    for &(g, level) in &key_plan.rotations {
        sink(EvalKey::Galois(g, keygen.galois_key_up_to(g, level)))?;
        tick(1);
    }
    if let Some(circuit) = key_plan.circuit.as_ref().and_then(PlanBootstraps::primary) {
        // The bootstrapping module makes conjugation, relinearisation and the encapsulation keys (the
        // rotation keys are all made above, so that the bar counts each of them).
        if let Some(pb) = progress {
            pb.set_message("conjugation, relinearisation, encapsulation keys");
        }
        let levels = KeyLevels {
            rotations: BTreeMap::new(),
            conjugation: key_plan.conjugation.unwrap_or(0),
            relinearization: key_plan.relinearization.unwrap_or(0),
        };
        let BootstrappingKeys {
            eval,
            to_sparse,
            from_sparse,
        } = BootstrapKeyGenerator::new(&mut keygen)?.generate_at_levels(
            &levels,
            circuit.boot_params().ephemeral_hamming_weight,
            circuit.boot_params().ephemeral_prime_bits,
            false,
        )?;
        if let Some(pb) = progress {
            pb.set_message("");
        }
        if let Some(k) = eval.relin {
            sink(EvalKey::Relinearization(k))?;
        }
        for (g, k) in eval.galois {
            sink(EvalKey::Galois(g, k))?;
        }
        sink(EvalKey::Encapsulation(EncapsulationKeys {
            to_sparse,
            from_sparse,
        }))?;
        tick(4);
    } else {
        if let Some(level) = key_plan.conjugation {
            let g = galois_element_for_conjugation(params.n());
            sink(EvalKey::Galois(g, keygen.galois_key_up_to(g, level)))?;
            tick(1);
        }
        if let Some(level) = key_plan.relinearization {
            sink(EvalKey::Relinearization(keygen.relin_key_up_to(level)))?;
            tick(1);
        }
    }
    Ok(ClientKeys {
        secret: keygen.into_secret_key(),
        public: public_key,
    })
}

/// [`generate_keys_with`], every key held in memory.
pub fn generate_keys(
    plan: &Plan,
    params: &Parameters,
    progress: Option<&ProgressBar>,
) -> Result<PlanKeys, ExecError> {
    let mut eval = EvaluationKeys {
        fingerprint: params.fingerprint(),
        relin: None,
        galois: BTreeMap::new(),
    };
    let mut bootstrap = None;
    let client = generate_keys_with(plan, params, progress, &mut |_| Ok(()), &mut |key| {
        match key {
            EvalKey::Relinearization(k) => eval.relin = Some(k),
            EvalKey::Galois(g, k) => {
                eval.galois.insert(g, k);
            }
            EvalKey::Encapsulation(e) => bootstrap = Some(e),
        }
        Ok(())
    })?;
    Ok(PlanKeys {
        secret: client.secret,
        public: client.public,
        eval,
        bootstrap,
    })
}

fn numel(sig: &TensorSignature) -> usize {
    sig.shape.iter().product()
}

/// Packs each input tensor (flat, row-major) into slot vectors per the plan's signatures (each layout
/// replicated with its period), encodes them at the stated level and scale and encrypts them with the
/// public key. Returns `[input][ct]`.
pub fn encrypt_inputs(
    plan: &Plan,
    params: &Parameters,
    public: &PublicKey,
    inputs: &[Vec<f64>],
) -> Result<Vec<Vec<Ciphertext>>, ExecError> {
    if inputs.len() != plan.inputs.len() {
        return Err(ExecError::Inputs {
            what: format!(
                "the plan takes {} input tensor(s), got {}",
                plan.inputs.len(),
                inputs.len()
            ),
        });
    }
    let encoder = Encoder::new(params);
    let mut encryptor = Encryptor::new(params, public.clone())?;
    let mut out = Vec::with_capacity(inputs.len());
    for (sig, data) in plan.inputs.iter().zip(inputs) {
        if data.len() != numel(sig) {
            return Err(ExecError::Inputs {
                what: format!(
                    "input \"{}\" has shape {:?} ({} values), got {} values",
                    sig.name,
                    sig.shape,
                    numel(sig),
                    data.len()
                ),
            });
        }
        let mut cts = Vec::with_capacity(sig.cts.len());
        for packed in &sig.cts {
            let slots: Vec<Complex64> = encode_layout(packed, data, plan.slots)
                .into_iter()
                .map(|c| Complex64::new(c.re, c.im))
                .collect();
            let pt = encoder.encode_complex(
                &slots,
                plan.slots,
                packed.level as usize,
                packed.log_scale.exp2(),
            )?;
            cts.push(encryptor.encrypt(&pt)?);
        }
        out.push(cts);
    }
    Ok(out)
}

/// The client's decryption side.
#[derive(Debug)]
pub struct PlanDecryptor {
    decryptor: Decryptor,
    encoder: Encoder,
}

impl PlanDecryptor {
    pub fn new(params: &Parameters, secret: SecretKey) -> Result<Self, ExecError> {
        Ok(Self {
            decryptor: Decryptor::new(secret)?,
            encoder: Encoder::new(params),
        })
    }

    /// The slot values of one ciphertext.
    pub fn decrypt_slots(&self, ct: &Ciphertext) -> Result<Vec<Complex64>, ExecError> {
        let pt = self.decryptor.decrypt(ct)?;
        Ok(self.encoder.decode_complex(&pt)?)
    }

    /// Reads a tensor (flat, row-major) out of its ciphertexts, per its layout.
    pub fn decrypt_tensor(
        &self,
        sig: &TensorSignature,
        cts: &[Ciphertext],
    ) -> Result<Vec<f64>, ExecError> {
        if cts.len() != sig.cts.len() {
            return Err(ExecError::Inputs {
                what: format!(
                    "tensor \"{}\" is held in {} ciphertext(s), got {}",
                    sig.name,
                    sig.cts.len(),
                    cts.len()
                ),
            });
        }
        let mut out = vec![0.0; numel(sig)];
        for (packed, ct) in sig.cts.iter().zip(cts) {
            let slots: Vec<fhec_ir::plan::C64> = self
                .decrypt_slots(ct)?
                .into_iter()
                .map(|c| fhec_ir::plan::C64::new(c.re, c.im))
                .collect();
            decode_runs(&packed.runs, &slots, &mut out);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `bootstrap_declaration` states `compute_levels` without building the circuit: pin it to the
    /// level the built circuit leaves, for every preset a plan can name.
    #[test]
    fn declared_output_level_is_the_circuits() {
        for name in crate::bootstrap::params::BASE_PRESETS {
            let (literal, spec) = bootstrap_declaration(name).unwrap();
            let preset = BootstrapPreset::named(name).unwrap();
            let params = Parameters::new(
                &literal,
                fhec_ir::ckks_params::AllowInsecure::YesForTestsOnly,
            )
            .unwrap();
            let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
            assert_eq!(spec.output_level as usize, circuit.output_level(), "{name}");
            assert!(
                !bootstrap_key_levels(name).unwrap().rotations.is_empty(),
                "{name}"
            );
        }
    }
}
