//! The server side: runs a plan's instructions on CKKS ciphertexts with the evaluation keys only.
//!
//! Scales. The plan states every value's scale as log2 of *nominal* sizes (a rescale subtracts the bit
//! size of the prime), while the runtime's primes lie a little below 2^bits. The executor keeps the true
//! scale in each ciphertext (so the message is never mislabelled) and absorbs the difference where it is
//! free: a plaintext or constant factor is encoded at the scale that puts the product exactly on the
//! plan's stated scale. Between such products the true scale drifts from the nominal one by at most the
//! primes' deviation from their bit sizes, which bounds the per-step check below.

use std::collections::{BTreeSet, HashMap, HashSet};
use std::sync::{OnceLock, RwLock};
use std::time::Instant;

use fhec_ir::plan::{CtId, CtOp, Instr, Plan, PtId};
use indicatif::ProgressBar;
use num_complex::Complex64;
use rayon::prelude::*;

use crate::bootstrap::{BootstrapCircuit, Bootstrapper};
use crate::ckks::{Ciphertext, Encoder, EvaluationKeys, Evaluator, Parameters, Plaintext};
use crate::error::RuntimeError;
use crate::exec::bootstraps::{BootstrapPairs, PlanBootstraps};
use crate::exec::client::{key_set, EncapsulationKeys};
use crate::exec::dataflow::Dataflow;
use crate::exec::error::ExecError;
use crate::exec::files::EvalKeyFile;
use crate::exec::fusion::FusedSum;
use crate::exec::keywindow::{rotate_hoisted_with, KeyWindow, LazyKeys};
use crate::ring::{Form, RnsPoly};

/// Relative tolerance on log2(scale) for values whose scale the executor sets exactly (products with a
/// plaintext or constant): f64 rounding of products and quotients of scales stays far below it.
pub const LOG_SCALE_REL_TOLERANCE: f64 = 1e-6;

/// Plaintexts encoded ahead, in parallel, when a run of independent plaintext operations comes up.
const ENCODE_WINDOW: usize = 16;

/// How far past the oldest instruction not yet run a parallel batch looks for ready instructions (far
/// enough to reach the next ciphertext's activation while one runs; the live-ciphertext limit bounds
/// what this can materialise).
const LOOKAHEAD: usize = 4096;

/// What the run produced, all still encrypted.
#[derive(Debug)]
pub struct ExecOutput {
    /// Per plan output, the ciphertext of each of its `PackedCt`s, in signature order.
    pub outputs: Vec<Vec<Ciphertext>>,
    /// Per block marker (plan order), its ciphertexts; empty unless blocks were kept.
    pub blocks: Vec<Vec<Ciphertext>>,
    pub stats: ExecStats,
}

/// Counters and timings of one run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExecStats {
    pub instructions: usize,
    pub seconds: f64,
    /// Per block marker (plan order): seconds from the previous marker's completion (or the start) to
    /// this one's.
    pub block_seconds: Vec<f64>,
    /// Rotations evaluated, and how many of them shared a hoisted decomposition.
    pub rotations: usize,
    pub hoisted_rotations: usize,
    pub bootstraps: usize,
    /// Additions whose operands' true scales differed (nominally equal) and were aligned by relabelling,
    /// and the largest relative change of a value this caused.
    pub scale_alignments: usize,
    pub max_alignment_rel: f64,
    /// Largest number of ciphertexts alive at once (values plus hoisted results).
    pub peak_live_ciphertexts: usize,
    /// The same for the plan run in order (the bound the parallel schedule keeps within a factor 2).
    pub sequential_peak_live_ciphertexts: usize,
    /// Largest memory of the live ciphertexts at once, and the same for the plan run in order (the
    /// parallel schedule stays under `ExecOptions::live_bytes_limit`, by default twice that).
    pub peak_live_bytes: u64,
    pub sequential_peak_live_bytes: u64,
    /// Most instructions computed at once (1 in order).
    pub widest_batch: usize,
    /// Fused multiply-accumulate trees run (`exec::fusion`: a tree of additions over plaintext
    /// products evaluated as one multiply-accumulate), the products they held, and those that ran
    /// one instruction at a time because the kernel does not take their operands (degree-2 products;
    /// also fused product chains run one by one, see `fused_mul_rescales`).
    pub fused_sums: usize,
    pub fused_products: usize,
    pub fused_fallbacks: usize,
    /// Fused products run (`exec::fusion::FusedProduct`: a ciphertext product, its relinearisation,
    /// optionally an addition, and the rescale, as one key switch ending in a ModDown + rescale).
    pub fused_mul_rescales: usize,
    /// Pairs of independent full-slot bootstraps run as one paired bootstrap
    /// (`PlanExecutor::set_bootstrap_pairing`; each pair also counts 2 in `bootstraps`).
    pub paired_bootstraps: usize,
    /// Instructions that updated their operand in place because it died there (a relinearisation, an
    /// addition into its left operand, a plaintext product...) instead of copying it first.
    pub in_place_ops: usize,
    /// Plaintexts encoded, and the largest number cached at once.
    pub plaintexts_encoded: usize,
    pub peak_cached_plaintexts: usize,
    /// Memory of the keys held for the whole run (all of them for an executor built from keys in
    /// memory; the bootstrapping and other shared keys for one reading its key file lazily).
    pub resident_key_bytes: u64,
    /// Window keys (the plan's own rotation keys, read from the key file at first use and dropped
    /// after the last): loads, seconds spent loading, and the most held at once.
    pub key_loads: usize,
    pub key_load_seconds: f64,
    pub peak_window_keys: usize,
    pub peak_window_key_bytes: u64,
    /// Window keys dropped under `ExecOptions::key_window_bytes` before their last use (each is loaded
    /// again, and counted again in `key_loads`).
    pub key_evictions: usize,
    /// Times an executor on a key file swapped the bootstrapping keys it holds for the next circuit
    /// phase's (`PlanBootstraps::phases`: dropping the circuits no longer in use, reading those coming
    /// into use), and the seconds that took. `resident_key_bytes` is then the largest phase's.
    pub circuit_key_swaps: usize,
    pub circuit_key_swap_seconds: f64,
    /// Over the swaps: circuit keys the outgoing phase held and the incoming one kept (cut to its
    /// level), and those read from the key file.
    pub circuit_keys_kept: usize,
    pub circuit_keys_read: usize,
    /// Where the run's wall time went, by kind of work (see [`OpSeconds`]).
    pub op_seconds: OpSeconds,
    /// What was held when the process's peak resident memory (VmHWM) last grew during the run (None
    /// where /proc is not readable, or if the run never raised it).
    pub peak_rss: Option<PeakSnapshot>,
}

/// The run's wall time by kind of work. A parallel batch's compute time is split among its
/// instructions in proportion to their own durations, so the fields add up to the run's wall time
/// (`other`: scheduling, storing and freeing values, the step checks).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct OpSeconds {
    /// Rotations and conjugations (key switches), hoisted groups included.
    pub rotations: f64,
    /// Ciphertext-ciphertext products and relinearisations.
    pub ct_ct_mults: f64,
    /// Products with a plaintext or a constant.
    pub ct_pt_mults: f64,
    /// Rescales and level drops.
    pub rescales: f64,
    /// Additions, subtractions, negations (with ciphertexts, plaintexts or constants).
    pub additions: f64,
    pub bootstraps: f64,
    /// Reading window keys from the key file (`key_load_seconds`).
    pub key_reads: f64,
    /// Circuit phase swaps (`circuit_key_swap_seconds`).
    pub key_swaps: f64,
    /// Encoding plaintexts and constants.
    pub encodes: f64,
    pub other: f64,
}

impl OpSeconds {
    /// The field an instruction's compute time goes to.
    fn slot(&mut self, op: &CtOp) -> &mut f64 {
        match op {
            CtOp::Rotate { .. } | CtOp::Conjugate { .. } => &mut self.rotations,
            CtOp::MulCt { .. } | CtOp::Relinearize { .. } => &mut self.ct_ct_mults,
            CtOp::MulPlain { .. } | CtOp::MulConst { .. } => &mut self.ct_pt_mults,
            CtOp::Rescale { .. } | CtOp::DropLevel { .. } => &mut self.rescales,
            CtOp::Bootstrap { .. } => &mut self.bootstraps,
            CtOp::Add { .. }
            | CtOp::Sub { .. }
            | CtOp::Neg { .. }
            | CtOp::AddPlain { .. }
            | CtOp::AddConst { .. } => &mut self.additions,
            CtOp::Input { .. } => &mut self.other,
        }
    }

    /// Sum of the fields (the run's wall time once `other` is set).
    pub fn total(&self) -> f64 {
        self.rotations
            + self.ct_ct_mults
            + self.ct_pt_mults
            + self.rescales
            + self.additions
            + self.bootstraps
            + self.key_reads
            + self.key_swaps
            + self.encodes
            + self.other
    }
}

/// What the server held right after the batch during which the process's peak resident memory
/// last grew (read after every batch: a peak inside a batch is attributed to that batch).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct PeakSnapshot {
    /// The oldest instruction of that batch, and its op.
    pub instruction: usize,
    pub op: String,
    /// VmHWM after the batch.
    pub rss_bytes: u64,
    /// The engine's keys (bootstrapping circuit keys, conjugation, relinearisation).
    pub engine_key_bytes: u64,
    pub window_key_bytes: u64,
    pub live_ciphertext_bytes: u64,
    /// Buffers idle in the scratch pool (`ring::scratch::kept_bytes`).
    pub scratch_pool_bytes: u64,
    pub cached_plaintexts: usize,
}

impl ExecStats {
    fn add(&mut self, c: &StepCounts) {
        self.rotations += c.rotations;
        self.hoisted_rotations += c.hoisted_rotations;
        self.bootstraps += c.bootstraps;
        self.scale_alignments += c.scale_alignments;
        self.max_alignment_rel = self.max_alignment_rel.max(c.max_alignment_rel);
        self.fused_sums += c.fused_sums;
        self.fused_products += c.fused_products;
        self.fused_fallbacks += c.fused_fallbacks;
        self.fused_mul_rescales += c.fused_mul_rescales;
        self.paired_bootstraps += c.paired_bootstraps;
        self.in_place_ops += c.in_place_ops;
    }
}

/// The counters one instruction contributes.
#[derive(Debug, Default)]
struct StepCounts {
    rotations: usize,
    hoisted_rotations: usize,
    bootstraps: usize,
    scale_alignments: usize,
    max_alignment_rel: f64,
    fused_sums: usize,
    fused_products: usize,
    fused_fallbacks: usize,
    fused_mul_rescales: usize,
    paired_bootstraps: usize,
    in_place_ops: usize,
}

/// One instruction's result, before it is stored.
#[derive(Debug)]
struct Step {
    index: usize,
    /// Seconds the instruction's computation took (0 for moves).
    seconds: f64,
    result: Ciphertext,
    /// Results of the hoist group's later rotations, by instruction.
    hoisted: Vec<(usize, Ciphertext)>,
    /// A paired bootstrap's second result, by instruction (stored and retired with this one).
    paired: Option<(usize, Ciphertext)>,
    counts: StepCounts,
}

/// The mutable state of one run.
#[derive(Debug)]
struct RunState {
    values: HashMap<CtId, Ciphertext>,
    hoisted: HashMap<usize, Ciphertext>,
    cache: HashMap<PtKey, Plaintext>,
    done: Vec<bool>,
    /// Per value, reads by instructions not yet run.
    remaining_uses: HashMap<CtId, usize>,
    /// Bytes of the ciphertexts in `values` and `hoisted`, and of operands handed to their last
    /// instruction to update in place (counted until the plan frees them, as the in-order count does).
    live_bytes: u64,
    /// Operands taken out of `values` for an in-place update, with their bytes, until freed.
    taken: HashMap<CtId, u64>,
    /// Values the plan has freed that instructions not yet run still read.
    free_due: HashSet<CtId>,
    /// Per constant, uses not yet run (its cached plaintexts go at zero).
    constant_remaining: HashMap<PtId, usize>,
    /// The oldest instruction not yet run.
    next: usize,
    window: KeyWindow,
}

fn ct_bytes(ct: &Ciphertext) -> u64 {
    ct.polys.iter().map(|p| p.data().len() as u64 * 8).sum()
}

impl RunState {
    fn drop_value(&mut self, v: CtId) {
        if let Some(ct) = self.values.remove(&v) {
            self.live_bytes -= ct_bytes(&ct);
        }
        if let Some(b) = self.taken.remove(&v) {
            self.live_bytes -= b;
        }
    }

    fn store_value(&mut self, v: CtId, ct: Ciphertext) {
        self.live_bytes += ct_bytes(&ct);
        if let Some(old) = self.values.insert(v, ct) {
            self.live_bytes -= ct_bytes(&old);
        }
    }

    /// Marks instruction `index` as run: counts down its operands' and constant's uses and frees what
    /// the plan frees once nothing still reads it.
    fn retire(&mut self, plan: &Plan, flow: &Dataflow, index: usize) {
        let ins = &plan.instrs[index];
        self.done[index] = true;
        for &v in &flow.reads[index] {
            if let Some(n) = self.remaining_uses.get_mut(&v) {
                *n = n.saturating_sub(1);
                if *n == 0 && self.free_due.remove(&v) {
                    self.drop_value(v);
                }
            }
        }
        for v in &ins.free_after {
            if self.remaining_uses.get(v).copied().unwrap_or(0) == 0 {
                self.drop_value(*v);
            } else {
                self.free_due.insert(*v);
            }
        }
        for &c in &flow.constants[index] {
            if let Some(n) = self.constant_remaining.get_mut(&c) {
                *n = n.saturating_sub(1);
                if *n == 0 {
                    self.cache.retain(|(k, _, _), _| *k != c);
                }
            }
        }
        while self.next < self.done.len() && self.done[self.next] {
            self.next += 1;
        }
    }
}

/// What the parallel schedule may hold at once: live ciphertexts (values plus hoisted results) and
/// their bytes, both including the batch being chosen.
#[derive(Debug)]
struct LiveLimits {
    count: usize,
    bytes: u64,
}

/// How to run.
#[derive(Debug, Default)]
pub struct ExecOptions {
    /// Keep a copy of each block marker's ciphertexts (for per-block error reports).
    pub keep_blocks: bool,
    /// Advanced by one per instruction; its message names a bootstrap while one runs.
    pub progress: Option<ProgressBar>,
    pub schedule: Schedule,
    /// Most bytes of live ciphertexts the parallel schedule may hold (it never holds fewer than the
    /// in-order run needs: the oldest instruction always runs). Default: twice the in-order peak.
    pub live_bytes_limit: Option<u64>,
    /// Most bytes of the plan's own rotation keys (the key window) to hold at once, for an executor
    /// reading its key file (`from_key_file`); keys beyond it are dropped, the one used furthest in
    /// the future first, and read again when needed. None: every key from its first to its last use.
    pub key_window_bytes: Option<u64>,
    /// Most bytes the scratch pool (`ring::scratch`) keeps between bootstraps: the run sets this
    /// bound (freeing what is kept beyond it), restores the pool's default around each batch that
    /// bootstraps (the pool is sized for a bootstrap's working set) and the previous bound at its
    /// end. The ciphertexts do not depend on it. None: the pool's bound is left alone.
    pub scratch_pool_bytes: Option<u64>,
}

/// Which instructions run at the same time. The CKKS kernels use rayon over RNS limbs either way.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Schedule {
    /// One instruction after another, in plan order.
    #[default]
    Sequential,
    /// Up to `width` independent instructions at once (rayon), with the live ciphertexts held under
    /// twice the in-order peak. The results are the same ciphertexts as in order: every operation is
    /// deterministic given its operands.
    Parallel { width: usize },
}

impl Schedule {
    /// `Parallel` as wide as the rayon pool.
    pub fn parallel() -> Self {
        Schedule::Parallel {
            width: rayon::current_num_threads(),
        }
    }
}

/// Executes one plan. Holds the evaluator (evaluation keys only: nothing here can decrypt).
#[derive(Debug)]
pub struct PlanExecutor<'p> {
    plan: &'p Plan,
    params: Parameters,
    encoder: Encoder,
    /// Bound of the drift of true scales from nominal ones (log2), see the module notes.
    drift_budget: f64,
    /// Scale of the factor of each plaintext/constant product (by instruction index), from
    /// [`exact_product_scales`].
    product_scales: HashMap<usize, f64>,
    /// The same with the labels a bootstrap pair lowers (`BootstrapPairs::shifts`; empty if none).
    paired_product_scales: HashMap<usize, f64>,
    /// Which instructions wait for which (for parallel batches and out-of-order freeing), with the
    /// plan's multiply-accumulate trees fused.
    flow: Dataflow,
    /// The same without fusion, built on the first run that asks for it (`set_fusion(false)`).
    unfused_flow: OnceLock<Dataflow>,
    /// With the sums fused but not the product chains (`set_product_fusion(false)`).
    sums_flow: OnceLock<Dataflow>,
    fuse: bool,
    fuse_products: bool,
    /// The keys read from the key file per run, when the executor was opened on one.
    lazy: Option<LazyKeys>,
    /// The evaluator, and which circuit phase's keys it holds (an executor on a key file with several
    /// phases swaps them during a run, between batches).
    engine: RwLock<EngineSlot>,
    /// The plan's bootstrapping circuits by slot count (all on the bootstrapper's keys).
    bootstraps: Option<PlanBootstraps>,
    /// Whether the engine's keys follow the circuit phases (a key file and more than one phase).
    phased: bool,
    /// The plan's independent full-slot bootstraps run two at a time, and whether runs pair them
    /// (`set_bootstrap_pairing`), with the empty set used when they do not.
    pairs: BootstrapPairs,
    no_pairs: BootstrapPairs,
    pair_bootstraps: bool,
}

/// What evaluates: an evaluator, or a bootstrapper (which holds the evaluator over the same keys).
#[derive(Debug)]
enum Engine {
    Plain(Evaluator),
    Bootstrapping(Box<Bootstrapper>),
}

impl Engine {
    fn eval(&self) -> &Evaluator {
        match self {
            Engine::Plain(e) => e,
            Engine::Bootstrapping(b) => b.evaluator(),
        }
    }
}

/// The engine with the circuit phase its keys serve.
#[derive(Debug)]
struct EngineSlot {
    /// `None` only while a phase swap reads the next phase's keys.
    engine: Option<Engine>,
    phase: usize,
    /// Memory of the switching keys the engine holds.
    key_bytes: u64,
}

/// The scratch pool's bound during a run (`ExecOptions::scratch_pool_bytes`): `narrow` between
/// bootstraps, `widen` (the pool's default) while one runs; dropped, the bound from before the run.
struct PoolBound {
    narrow: usize,
    before: usize,
}

impl PoolBound {
    fn set(narrow: usize) -> Self {
        let before = crate::ring::scratch::set_max_kept_bytes(Some(narrow));
        Self { narrow, before }
    }
    fn widen(&self) {
        crate::ring::scratch::set_max_kept_bytes(None);
    }
    fn narrow(&self) {
        crate::ring::scratch::set_max_kept_bytes(Some(self.narrow));
    }
}

impl Drop for PoolBound {
    fn drop(&mut self) {
        crate::ring::scratch::set_max_kept_bytes(Some(self.before));
    }
}

fn poisoned<T>(_: T) -> ExecError {
    ExecError::Inputs {
        what: "a run panicked while swapping the bootstrapping keys; build the executor again"
            .into(),
    }
}

/// A plaintext cache key: constant, level, scale bits.
type PtKey = (PtId, usize, u64);

fn node_label(plan: &Plan, ins: &Instr) -> String {
    ins.node
        .and_then(|n| plan.nodes.get(n as usize))
        .map(|n| format!(" of node {n}"))
        .unwrap_or_default()
}

impl<'p> PlanExecutor<'p> {
    /// Checks that the keys and parameters belong together and that the parameters are the plan's.
    pub fn new(
        plan: &'p Plan,
        params: &Parameters,
        keys: EvaluationKeys,
    ) -> Result<Self, ExecError> {
        Self::with_bootstrap(plan, params, keys, None)
    }

    /// As [`PlanExecutor::new`], with the encapsulation keys a bootstrapping plan needs (from
    /// `generate_keys`); the bootstrapping circuit is the preset whose literal is the plan's parameters.
    pub fn with_bootstrap(
        plan: &'p Plan,
        params: &Parameters,
        keys: EvaluationKeys,
        bootstrap: Option<EncapsulationKeys>,
    ) -> Result<Self, ExecError> {
        check_params(plan, params)?;
        let set = PlanBootstraps::new(plan, params)?;
        Self::build(plan, params, keys, bootstrap, set, None)
    }

    /// The server on an evaluation-keys file (`fhec keygen`'s eval.keys): the bootstrapping circuit's
    /// keys, conjugation and relinearisation are read now and held; each of the plan's other rotation
    /// keys is read when a run first needs it and dropped after its last use (see `keywindow`).
    pub fn from_key_file(
        plan: &'p Plan,
        params: &Parameters,
        file: EvalKeyFile,
    ) -> Result<Self, ExecError> {
        check_params(plan, params)?;
        let set = PlanBootstraps::new(plan, params)?;
        // The keys of the first phase's circuits are held now; the window serves every plan rotation
        // whose key some phase's circuits lack (`resident_elements`).
        let resident = crate::exec::keywindow::resident_elements(params, set.as_ref());
        let served = crate::exec::client::ServedLevels::new(plan, params, set.as_ref());
        let keys = file.load_set_up_to(
            crate::exec::keywindow::phase_elements(params, set.as_ref(), 0)
                .into_iter()
                .map(|t| (t, served.in_phase(0, t))),
        )?;
        let bootstrap = match set {
            Some(_) => file.load_encapsulation()?,
            None => None,
        };
        let flow = Dataflow::new(plan);
        let lazy = LazyKeys::new(plan, params, &flow, &resident, file, served)?;
        Self::build(plan, params, keys, bootstrap, set, Some(lazy))
    }

    fn build(
        plan: &'p Plan,
        params: &Parameters,
        keys: EvaluationKeys,
        bootstrap: Option<EncapsulationKeys>,
        bootstraps: Option<PlanBootstraps>,
        lazy: Option<LazyKeys>,
    ) -> Result<Self, ExecError> {
        let key_bytes = crate::exec::client::held_key_bytes(&keys);
        let phased = lazy.is_some() && bootstraps.as_ref().is_some_and(|s| s.phases().len() > 1);
        let mut bootstraps = bootstraps;
        let flow = Dataflow::fused(plan, true);
        // Before the full circuit moves into the bootstrapper: the pairs need its shape.
        let pairs = bootstraps.as_ref().map_or_else(
            || BootstrapPairs::none(plan.instrs.len()),
            |set| BootstrapPairs::find(plan, set, &flow.deps, flow.single_assignment),
        );
        let circuit: Option<BootstrapCircuit> = bootstraps
            .as_mut()
            .and_then(PlanBootstraps::bootstrapper_circuit);
        let engine = match (circuit, bootstrap) {
            (None, _) => Engine::Plain(Evaluator::new(params, keys)?),
            (Some(_), None) => {
                return Err(ExecError::BootstrapUnsupported {
                    index: first_bootstrap(plan).unwrap_or(0),
                    node: ": no encapsulation keys were given".into(),
                })
            }
            (Some(circuit), Some(extra)) => {
                Engine::Bootstrapping(Box::new(Bootstrapper::new(circuit, extra.join(keys))?))
            }
        };
        let lit = params.literal();
        // Each rescale divides by an actual prime q_i instead of 2^bits_i; a product of two drifted values
        // adds their drifts, and repeated squarings (x^2, x^4, ..., x^32 in the ReLU polynomials) double
        // them each time, hence the factor. Real divergences (a missing rescale, a wrong factor scale)
        // are whole bits.
        let drift: f64 = params
            .q()
            .iter()
            .zip(&lit.log_q)
            .skip(1)
            .map(|(&q, &b)| ((q as f64).log2() - b as f64).abs())
            .sum();
        Ok(Self {
            plan,
            params: params.clone(),
            encoder: Encoder::new(params),
            drift_budget: 64.0 * drift,
            product_scales: exact_product_scales(plan, params),
            paired_product_scales: if pairs.shifts.is_empty() {
                HashMap::new()
            } else {
                exact_product_scales_with(plan, params, &|i| {
                    plan.instrs[i].log_scale + pairs.shifts.get(&i).copied().unwrap_or(0.0)
                })
            },
            flow,
            unfused_flow: OnceLock::new(),
            sums_flow: OnceLock::new(),
            fuse: true,
            fuse_products: true,
            lazy,
            engine: RwLock::new(EngineSlot {
                engine: Some(engine),
                phase: 0,
                key_bytes,
            }),
            bootstraps,
            phased,
            pairs,
            no_pairs: BootstrapPairs::none(plan.instrs.len()),
            pair_bootstraps: true,
        })
    }

    /// Swaps the engine's bootstrapping keys for circuit phase `phase`'s: the keys both phases use
    /// are kept (cut to the new phase's level where it needs less), the others dropped first, then
    /// the missing ones (the new circuits' own rotations, a shared key the new phase needs at a higher
    /// level than it was held) read from the key file, so that one phase's keys are held at a time.
    /// The encapsulation keys stay. Returns the bytes of the keys now held.
    fn swap_phase(&self, phase: usize, stats: &mut ExecStats) -> Result<u64, ExecError> {
        let (Some(lazy), Some(set)) = (&self.lazy, &self.bootstraps) else {
            return Err(ExecError::Inputs {
                what: "circuit phases need an executor on a key file".into(),
            });
        };
        let start = Instant::now();
        let mut slot = self.engine.write().map_err(poisoned)?;
        let wanted: Vec<(u64, Option<usize>)> =
            crate::exec::keywindow::phase_elements(&self.params, Some(set), phase)
                .into_iter()
                .map(|t| (t, lazy.served.in_phase(phase, t)))
                .collect();
        let (mut kept, extra) = match slot.engine.take() {
            Some(Engine::Bootstrapping(b)) => {
                let (eval, extra) = EncapsulationKeys::split(b.into_keys());
                (eval, Some(extra))
            }
            Some(Engine::Plain(e)) => (e.into_keys(), None),
            None => (key_set::empty(&self.params), None),
        };
        let mut keys = key_set::empty(&self.params);
        let mut missing = Vec::new();
        for &(tag, level) in &wanted {
            let held = key_set::take(&mut kept, tag);
            match (held, level) {
                (Some(k), Some(l)) if k.max_level() >= l => {
                    key_set::insert(
                        &mut keys,
                        tag,
                        crate::exec::files::truncate_key(&self.params, k, l),
                    );
                    stats.circuit_keys_kept += 1;
                }
                (other, _) => {
                    drop(other);
                    missing.push((tag, level));
                }
            }
        }
        // What the new phase does not use goes before anything is read.
        drop(kept);
        let read = lazy.file.load_set_up_to(missing.iter().copied())?;
        stats.circuit_keys_read += missing.iter().filter(|(t, _)| lazy.file.has(*t)).count();
        key_set::extend(&mut keys, read);
        let key_bytes = crate::exec::client::held_key_bytes(&keys);
        let extra = match extra {
            Some(e) => e,
            None => lazy
                .file
                .load_encapsulation()?
                .ok_or(ExecError::BootstrapUnsupported {
                    index: first_bootstrap(self.plan).unwrap_or(0),
                    node: ": the key file holds no encapsulation keys".into(),
                })?,
        };
        let circuit = set.smallest().cloned().ok_or(ExecError::Inputs {
            what: "the plan's bootstrapping circuits were not built".into(),
        })?;
        slot.engine = Some(Engine::Bootstrapping(Box::new(Bootstrapper::new(
            circuit,
            extra.join(keys),
        )?)));
        slot.phase = phase;
        slot.key_bytes = key_bytes;
        stats.circuit_key_swaps += 1;
        stats.circuit_key_swap_seconds += start.elapsed().as_secs_f64();
        Ok(key_bytes)
    }

    pub fn params(&self) -> &Parameters {
        &self.params
    }

    /// Whether runs fuse the plan's multiply-accumulate trees and (unless `set_product_fusion(false)`)
    /// its product chains (`exec::fusion`; on by default). The fused sums give the same ciphertexts
    /// bit for bit (tested), the fused products the same within their rounding (one division by
    /// P q_l instead of two); off is for comparisons.
    pub fn set_fusion(&mut self, on: bool) {
        self.fuse = on;
    }

    /// Whether runs (with fusion on) also fuse the plan's product chains, MulCt -> Relinearize ->
    /// [Add] -> Rescale, into one key switch ending in a ModDown + rescale (`exec::fusion`; on by
    /// default). Unlike the sums, this changes the ciphertexts: one rounding division by P q_l instead
    /// of one by P and one by q_l (tested against the unfused run and the simulator).
    pub fn set_product_fusion(&mut self, on: bool) {
        self.fuse_products = on;
    }

    /// Whether runs refresh the plan's independent full-slot bootstraps two at a time, each pair as
    /// one paired bootstrap (`exec::bootstraps::BootstrapPairs`; on by default): the first of a pair
    /// waits until the second's input is computed (its cone runs first), then both run as one step.
    /// Off: today's schedule and ciphertexts exactly.
    pub fn set_bootstrap_pairing(&mut self, on: bool) {
        self.pair_bootstraps = on;
    }

    /// The bootstrap pairs the plan has (whether or not runs pair them), in plan order.
    pub fn bootstrap_pairs(&self) -> &[(usize, usize)] {
        &self.pairs.pairs
    }

    /// The plan's log2 scale of instruction `index`'s value, lowered where a pair relabels its
    /// input's cone (`BootstrapPairs::shifts`, with pairing on).
    fn label(&self, index: usize) -> f64 {
        self.plan.instrs[index].log_scale
            + self.pairing().shifts.get(&index).copied().unwrap_or(0.0)
    }

    /// The pairs runs use now.
    fn pairing(&self) -> &BootstrapPairs {
        if self.pair_bootstraps {
            &self.pairs
        } else {
            &self.no_pairs
        }
    }

    /// The tolerance on log2(scale) of the check after each instruction.
    pub fn log_scale_tolerance(&self, log_scale: f64) -> f64 {
        LOG_SCALE_REL_TOLERANCE * log_scale.abs().max(1.0) + self.drift_budget
    }

    fn encode_constant(
        &self,
        c: PtId,
        level: usize,
        scale: f64,
    ) -> Result<Plaintext, RuntimeError> {
        let slots = self.plan.slots;
        let constant = self
            .plan
            .constants
            .get(c.0 as usize)
            .ok_or(RuntimeError::Internal {
                what: "constant index out of range",
            })?;
        // One period of the constant, expanded in one pass (`ConstData::at` per slot would scan every
        // run of a `Runs` constant for each slot), and encoded over one period: the period divides the
        // slots, so the plaintext lies in a subring and the FFT runs over the period only
        // (`Encoder::encode_periodic`; the small model's 2262 constants have periods 2 to 16384 of
        // 32768 slots).
        let values: Vec<Complex64> = if constant.data.is_real() {
            let mut period = Vec::new();
            constant.data.expand_real_into(&mut period);
            period.into_iter().map(|v| Complex64::new(v, 0.0)).collect()
        } else {
            constant
                .data
                .expand()
                .into_iter()
                .map(|v| Complex64::new(v.re, v.im))
                .collect()
        };
        if values.is_empty() {
            return Err(RuntimeError::Internal {
                what: "constant with no values",
            });
        }
        self.encoder
            .encode_periodic(&values, slots, level, scale, false)
    }

    /// Runs the plan on `inputs[i][j]`, the ciphertext of `plan.inputs[i].cts[j]`.
    ///
    /// Instructions run in batches: each batch holds the oldest instruction not yet run (so the run
    /// always advances, and with `Schedule::Sequential` it is exactly the plan order) plus, with
    /// `Schedule::Parallel`, later instructions whose operands exist, up to the width, while the live
    /// ciphertexts stay under twice the in-order peak. A batch's instructions run at once with rayon;
    /// the CKKS kernels inside them share the same pool (rayon over RNS limbs).
    pub fn run(
        &self,
        inputs: Vec<Vec<Ciphertext>>,
        options: &ExecOptions,
    ) -> Result<ExecOutput, ExecError> {
        let plan = self.plan;
        let flow = if self.fuse && self.fuse_products {
            &self.flow
        } else if self.fuse {
            self.sums_flow.get_or_init(|| Dataflow::fused(plan, false))
        } else {
            self.unfused_flow.get_or_init(|| Dataflow::new(plan))
        };
        let start = Instant::now();
        if inputs.len() != plan.inputs.len()
            || inputs
                .iter()
                .zip(&plan.inputs)
                .any(|(cts, sig)| cts.len() != sig.cts.len())
        {
            return Err(ExecError::Inputs {
                what: format!(
                    "the plan takes {} input ciphertext(s) ({} tensor(s)), got {} in {} tensor(s)",
                    plan.inputs.iter().map(|s| s.cts.len()).sum::<usize>(),
                    plan.inputs.len(),
                    inputs.iter().map(Vec::len).sum::<usize>(),
                    inputs.len()
                ),
            });
        }
        let mut inputs: Vec<Vec<Option<Ciphertext>>> = inputs
            .into_iter()
            .map(|v| v.into_iter().map(Some).collect())
            .collect();
        let width = match options.schedule {
            Schedule::Parallel { width } if flow.single_assignment => width.max(1),
            _ => 1,
        };
        let limits = LiveLimits {
            count: 2 * flow.sequential_peak.max(1),
            bytes: options
                .live_bytes_limit
                .unwrap_or(2 * flow.sequential_peak_bytes),
        };
        let total_bootstraps = plan
            .instrs
            .iter()
            .filter(|i| matches!(i.op, CtOp::Bootstrap { .. }))
            .count();

        let mut block_of_value: HashMap<CtId, Vec<(usize, usize)>> = HashMap::new();
        for (b, marker) in plan.blocks.iter().enumerate() {
            for (k, ct) in marker.tensor.cts.iter().enumerate() {
                block_of_value.entry(ct.value).or_default().push((b, k));
            }
        }
        let mut blocks: Vec<Vec<Option<Ciphertext>>> = plan
            .blocks
            .iter()
            .map(|m| vec![None; m.tensor.cts.len()])
            .collect();
        let mut block_done_at: Vec<f64> = vec![0.0; plan.blocks.len()];

        let mut state = RunState {
            values: HashMap::new(),
            hoisted: HashMap::new(),
            cache: HashMap::new(),
            done: vec![false; plan.instrs.len()],
            remaining_uses: flow.uses.clone(),
            free_due: HashSet::new(),
            constant_remaining: flow.constant_uses.clone(),
            live_bytes: 0,
            taken: HashMap::new(),
            next: 0,
            window: KeyWindow::new(self.lazy.as_ref(), options.key_window_bytes),
        };
        let mut stats = ExecStats::default();
        let mut resident_peak = self.engine.read().map_err(poisoned)?.key_bytes;
        // The pool's bound between bootstraps, restored when the run ends (also on an error).
        let pool = options
            .scratch_pool_bytes
            .map(|b| PoolBound::set(usize::try_from(b).unwrap_or(usize::MAX)));
        let mut rss_high = crate::exec::memory::peak_rss_bytes().unwrap_or(0);

        while state.next < plan.instrs.len() {
            if let (true, Some(set)) = (self.phased, &self.bootstraps) {
                let want = set.phase_at(state.next);
                if self.engine.read().map_err(poisoned)?.phase != want {
                    resident_peak = resident_peak.max(self.swap_phase(want, &mut stats)?);
                }
            }
            let slot = self.engine.read().map_err(poisoned)?;
            let engine = slot.engine.as_ref().ok_or(ExecError::Inputs {
                what: "the bootstrapping keys were not read back after a phase swap".into(),
            })?;
            let batch = self.select_batch(flow, &state, width, &limits, slot.phase, engine.eval());
            let encode_start = Instant::now();
            self.encode_ahead(flow, &batch, &mut state, &mut stats)?;
            stats.op_seconds.encodes += encode_start.elapsed().as_secs_f64();
            let boots = batch
                .iter()
                .filter(|&&i| matches!(plan.instrs[i].op, CtOp::Bootstrap { .. }))
                .map(|&i| 1 + usize::from(self.pairing().partner(i).is_some()))
                .sum::<usize>();
            if let (Some(pb), true) = (&options.progress, boots > 0) {
                pb.set_message(format!(
                    "bootstrapping ({} of {total_bootstraps})",
                    stats.bootstraps + boots
                ));
            }
            // Moves (inputs, hoisted results) need mutable access and no work; the rest computes.
            let mut steps: Vec<Step> = Vec::with_capacity(batch.len());
            let mut compute = Vec::with_capacity(batch.len());
            // Members of fused sums: nothing to do but retire them (their root computes and checks them).
            let mut members = Vec::new();
            for &index in &batch {
                if flow.fusion.is_member(index) {
                    members.push(index);
                } else if flow.is_move(plan, index) {
                    steps.push(self.move_value(index, &mut inputs, &mut state)?);
                } else {
                    compute.push(index);
                }
            }
            stats.widest_batch = stats.widest_batch.max(compute.len());
            state.window.load_for(
                self.lazy.as_ref(),
                &self.params,
                &compute,
                state.next,
                engine.eval(),
            )?;
            if let (Some(p), true) = (&pool, boots > 0) {
                p.widen();
            }
            // Operands that die at their instruction are handed to it to update in place.
            let owned: Vec<Option<Ciphertext>> = compute
                .iter()
                .map(|&i| self.take_dying(flow, &mut state, i))
                .collect();
            let compute_start = Instant::now();
            let computed: Vec<Result<Step, ExecError>> = if compute.len() <= 1 {
                compute
                    .iter()
                    .zip(owned)
                    .map(|(&i, own)| {
                        let (values, cache, window) = (&state.values, &state.cache, &state.window);
                        self.step(flow, engine, i, own, values, cache, window)
                    })
                    .collect()
            } else {
                compute
                    .par_iter()
                    .zip(owned)
                    .map(|(&i, own)| {
                        let (values, cache, window) = (&state.values, &state.cache, &state.window);
                        self.step(flow, engine, i, own, values, cache, window)
                    })
                    .collect()
            };
            let compute_seconds = compute_start.elapsed().as_secs_f64();
            drop(slot);
            if let (Some(p), true) = (&pool, boots > 0) {
                p.narrow();
            }
            for step in computed {
                steps.push(step?);
            }
            steps.sort_by_key(|s| s.index);
            let busy: f64 = steps.iter().map(|s| s.seconds).sum();
            for step in &steps {
                if busy > 0.0 {
                    let share = compute_seconds * step.seconds / busy;
                    // A fused sum is its products (and their additions) in one kernel.
                    if flow.fusion.sum_at(step.index).is_some() {
                        stats.op_seconds.ct_pt_mults += share;
                    } else if flow.fusion.product_at(step.index).is_some() {
                        // A fused product is a ciphertext product whose relinearisation also
                        // rescales: its time goes to the products (its rescale's to none).
                        stats.op_seconds.ct_ct_mults += share;
                    } else {
                        *stats.op_seconds.slot(&plan.instrs[step.index].op) += share;
                    }
                }
            }
            if boots > 0 {
                if let Some(pb) = &options.progress {
                    pb.set_message("");
                }
            }

            // Commit: store every result first (the batch's results all exist at once), then free.
            let now = start.elapsed().as_secs_f64();
            let mut executed = Vec::with_capacity(steps.len() + members.len());
            executed.extend(members);
            for step in steps {
                let ins = &plan.instrs[step.index];
                stats.add(&step.counts);
                if let Some(slots) = block_of_value.get(&ins.out) {
                    for &(b, k) in slots {
                        if options.keep_blocks {
                            blocks[b][k] = Some(step.result.clone());
                        }
                        block_done_at[b] = now;
                    }
                }
                state.store_value(ins.out, step.result);
                state.live_bytes += step.hoisted.iter().map(|(_, c)| ct_bytes(c)).sum::<u64>();
                state.hoisted.extend(step.hoisted);
                executed.push(step.index);
                // A paired bootstrap's second: stored and retired with its lead.
                if let Some((second, result)) = step.paired {
                    let out = plan.instrs[second].out;
                    if let Some(slots) = block_of_value.get(&out) {
                        for &(b, k) in slots {
                            if options.keep_blocks {
                                blocks[b][k] = Some(result.clone());
                            }
                            block_done_at[b] = now;
                        }
                    }
                    state.store_value(out, result);
                    executed.push(second);
                }
            }
            stats.peak_live_ciphertexts = stats
                .peak_live_ciphertexts
                .max(state.values.len() + state.hoisted.len());
            stats.peak_live_bytes = stats.peak_live_bytes.max(state.live_bytes);
            for index in executed {
                state.retire(plan, flow, index);
                state.window.release(self.lazy.as_ref(), index);
                if let Some(pb) = &options.progress {
                    pb.inc(1);
                }
            }
            stats.peak_cached_plaintexts = stats.peak_cached_plaintexts.max(state.cache.len());
            if let Some(rss) = crate::exec::memory::peak_rss_bytes() {
                if rss > rss_high {
                    rss_high = rss;
                    let first = batch.first().copied().unwrap_or(0);
                    stats.peak_rss = Some(PeakSnapshot {
                        instruction: first,
                        op: plan.instrs[first].op.name().to_string(),
                        rss_bytes: rss,
                        engine_key_bytes: self.engine.read().map_err(poisoned)?.key_bytes,
                        window_key_bytes: state.window.bytes(),
                        live_ciphertext_bytes: state.live_bytes,
                        scratch_pool_bytes: crate::ring::scratch::kept_bytes() as u64,
                        cached_plaintexts: state.cache.len(),
                    });
                }
            }
        }
        drop(pool);

        let values = &state.values;
        let take = |what: String, value: CtId| {
            values
                .get(&value)
                .cloned()
                .ok_or(ExecError::MissingValue { what, value })
        };
        let outputs = plan
            .outputs
            .iter()
            .map(|sig| {
                sig.cts
                    .iter()
                    .map(|c| take(format!("output \"{}\"", sig.name), c.value))
                    .collect::<Result<Vec<_>, _>>()
            })
            .collect::<Result<Vec<_>, _>>()?;
        let blocks = if options.keep_blocks {
            blocks
                .into_iter()
                .zip(&plan.blocks)
                .map(|(cts, m)| {
                    cts.into_iter()
                        .zip(&m.tensor.cts)
                        .map(|(ct, p)| {
                            ct.ok_or(ExecError::MissingValue {
                                what: format!("block \"{}\"", m.name),
                                value: p.value,
                            })
                        })
                        .collect::<Result<Vec<_>, _>>()
                })
                .collect::<Result<Vec<_>, _>>()?
        } else {
            Vec::new()
        };
        // Block times: from the previous completed block (in time order) to this one.
        let mut order: Vec<usize> = (0..block_done_at.len()).collect();
        order.sort_by(|&a, &b| block_done_at[a].total_cmp(&block_done_at[b]));
        let mut block_seconds = vec![0.0; block_done_at.len()];
        let mut previous = 0.0;
        for b in order {
            block_seconds[b] = block_done_at[b] - previous;
            previous = block_done_at[b];
        }
        stats.block_seconds = block_seconds;
        stats.instructions = plan.instrs.len();
        stats.sequential_peak_live_ciphertexts = flow.sequential_peak;
        stats.sequential_peak_live_bytes = flow.sequential_peak_bytes;
        stats.resident_key_bytes = resident_peak;
        stats.key_loads = state.window.loads;
        stats.key_load_seconds = state.window.load_seconds;
        stats.peak_window_keys = state.window.peak_keys;
        stats.peak_window_key_bytes = state.window.peak_bytes;
        stats.key_evictions = state.window.evictions;
        stats.seconds = start.elapsed().as_secs_f64();
        stats.op_seconds.key_reads = stats.key_load_seconds;
        stats.op_seconds.key_swaps = stats.circuit_key_swap_seconds;
        stats.op_seconds.other = (stats.seconds - stats.op_seconds.total()).max(0.0);
        Ok(ExecOutput {
            outputs,
            blocks,
            stats,
        })
    }

    /// The next batch: the oldest instruction not yet run, then (for `width` > 1) later ready ones in
    /// plan order within the look-ahead, up to `width` computing instructions and while the live
    /// ciphertexts plus the batch's results stay under the limits (count and bytes). Moves ride along
    /// without counting against the width.
    fn select_batch(
        &self,
        flow: &Dataflow,
        state: &RunState,
        width: usize,
        limits: &LiveLimits,
        phase: usize,
        eval: &Evaluator,
    ) -> Vec<usize> {
        let plan = self.plan;
        let pairs = self.pairing();
        let deps_done = |j: usize| flow.deps[j].iter().all(|&d| state.done[d]);
        // A pair's lead waits for its second's input too; the second is computed by the lead.
        let ready = |j: usize| {
            !state.done[j]
                && !pairs.is_second(j)
                && deps_done(j)
                && pairs.partner(j).is_none_or(deps_done)
        };
        // A pair's lead and its second's result.
        let result_bytes =
            |j: usize| flow.result_bytes[j] + pairs.partner(j).map_or(0, |b| flow.result_bytes[b]);
        let horizon = (state.next + LOOKAHEAD).min(plan.instrs.len());
        // The oldest instruction that can run: the oldest not yet run, unless it leads a pair whose
        // second's input is still to come (then the oldest of that input's cone that is ready, or an
        // unrelated one; neither depends on the lead).
        let first = if pairs.pairs.is_empty() {
            state.next
        } else {
            (state.next..horizon)
                .find(|&j| ready(j))
                .unwrap_or(state.next)
        };
        let mut batch = vec![first];
        if width <= 1 {
            return batch;
        }
        let mut computing = usize::from(!flow.is_move(plan, first));
        let live = state.values.len() + state.hoisted.len();
        let mut bytes = state.live_bytes + result_bytes(first);
        let end = (first + LOOKAHEAD).min(plan.instrs.len());
        for j in first + 1..end {
            if computing >= width || live + batch.len() >= limits.count {
                break;
            }
            if bytes + result_bytes(j) > limits.bytes {
                continue;
            }
            if !ready(j) {
                continue;
            }
            // Only the oldest instruction loads keys: the window grows in plan order.
            if !state.window.ready(self.lazy.as_ref(), j, eval) {
                continue;
            }
            // Nor does anything run ahead into the next circuit phase (whose keys come at its start).
            if self.phased
                && self
                    .bootstraps
                    .as_ref()
                    .is_some_and(|s| s.phase_at(j) != phase)
            {
                continue;
            }
            batch.push(j);
            bytes += result_bytes(j);
            if !flow.is_move(plan, j) {
                computing += 1;
            }
        }
        batch
    }

    /// Encodes, together and in parallel, the plaintexts the batch needs that are not cached, with those
    /// of the next `ENCODE_WINDOW` instructions whose operands exist (BSGS diagonals come in runs).
    fn encode_ahead(
        &self,
        flow: &Dataflow,
        batch: &[usize],
        state: &mut RunState,
        stats: &mut ExecStats,
    ) -> Result<(), ExecError> {
        let plan = self.plan;
        let missing = batch.iter().find(|&&i| {
            self.plain_keys(flow, i, &state.values)
                .iter()
                .any(|k| !state.cache.contains_key(k))
        });
        let Some(&first_missing) = missing else {
            return Ok(());
        };
        let window_end = (state.next + ENCODE_WINDOW).min(plan.instrs.len());
        let wanted: BTreeSet<PtKey> = batch
            .iter()
            .copied()
            .chain(state.next..window_end)
            .filter(|&j| !state.done[j])
            .flat_map(|j| self.plain_keys(flow, j, &state.values))
            .filter(|k| !state.cache.contains_key(k))
            .collect();
        let ins = &plan.instrs[first_missing];
        let encoded = wanted
            .into_par_iter()
            .map(|(c, level, bits)| {
                Ok((
                    (c, level, bits),
                    self.encode_constant(c, level, f64::from_bits(bits))?,
                ))
            })
            .collect::<Result<Vec<_>, RuntimeError>>()
            .map_err(|source| ExecError::Instr {
                index: first_missing,
                op: ins.op.name(),
                node: node_label(plan, ins),
                source,
            })?;
        stats.plaintexts_encoded += encoded.len();
        state.cache.extend(encoded);
        stats.peak_cached_plaintexts = stats.peak_cached_plaintexts.max(state.cache.len());
        Ok(())
    }

    /// An instruction that only moves a ciphertext: an input, or a rotation its hoist leader computed.
    fn move_value(
        &self,
        index: usize,
        inputs: &mut [Vec<Option<Ciphertext>>],
        state: &mut RunState,
    ) -> Result<Step, ExecError> {
        let ins = &self.plan.instrs[index];
        let op = ins.op.name();
        let mut counts = StepCounts::default();
        let result = match ins.op {
            CtOp::Input { input, ct } => inputs
                .get_mut(input as usize)
                .and_then(|v| v.get_mut(ct as usize))
                .and_then(Option::take)
                .ok_or_else(|| ExecError::Malformed {
                    index,
                    op,
                    what: format!("input {input} ciphertext {ct} does not exist or is used twice"),
                })?,
            _ => {
                counts.rotations += 1;
                counts.hoisted_rotations += 1;
                let r = state
                    .hoisted
                    .remove(&index)
                    .ok_or_else(|| ExecError::Malformed {
                        index,
                        op,
                        what: "the hoisted rotation's group leader produced no result for it"
                            .into(),
                    })?;
                // Stored again as a value with the batch.
                state.live_bytes -= ct_bytes(&r);
                r
            }
        };
        self.check(index, ins, &result)?;
        Ok(Step {
            index,
            seconds: 0.0,
            result,
            hoisted: Vec::new(),
            paired: None,
            counts,
        })
    }

    /// Computes instruction `index` from the stored values (read only, so that independent instructions
    /// can compute at once) and checks the result against the plan.
    #[allow(
        clippy::too_many_arguments,
        reason = "the run's read-only state, shared by the batch's instructions, and the owned operand"
    )]
    fn step(
        &self,
        flow: &Dataflow,
        engine: &Engine,
        index: usize,
        owned: Option<Ciphertext>,
        values: &HashMap<CtId, Ciphertext>,
        cache: &HashMap<PtKey, Plaintext>,
        window: &KeyWindow,
    ) -> Result<Step, ExecError> {
        let started = Instant::now();
        let plan = self.plan;
        let ins = &plan.instrs[index];
        let op = ins.op.name();
        let wrap = |source: RuntimeError| ExecError::Instr {
            index,
            op,
            node: node_label(plan, ins),
            source,
        };
        let get = |v: CtId| live_value(values, v, index, op);
        let mut counts = StepCounts::default();
        let mut hoisted = Vec::new();
        let mut paired = None;
        let eval = engine.eval();
        // The operand `take_dying` handed over (it dies here), else a copy of the stored one.
        let in_place = owned.is_some();
        counts.in_place_ops = usize::from(in_place);
        // A plaintext's cache key from the operand handed over (no longer among the stored values).
        let owned_key = owned.as_ref().map(|xv| self.plain_key_for(index, ins, xv));
        let mut owned = owned;
        let mut take = |v: CtId| -> Result<Ciphertext, ExecError> {
            match owned.take() {
                Some(ct) => Ok(ct),
                None => get(v).cloned(),
            }
        };
        if let Some(product) = flow.fusion.product_at(index) {
            let result = self.fused_product(eval, product, values, &mut counts)?;
            self.check(index, ins, &result)?;
            return Ok(Step {
                index,
                seconds: started.elapsed().as_secs_f64(),
                result,
                hoisted,
                paired: None,
                counts,
            });
        }
        if let Some(sum) = flow.fusion.sum_at(index) {
            let result = self.fused_sum(eval, sum, values, cache, &mut counts)?;
            self.check(index, ins, &result)?;
            return Ok(Step {
                index,
                seconds: started.elapsed().as_secs_f64(),
                result,
                hoisted,
                paired: None,
                counts,
            });
        }
        let result: Ciphertext = match ins.op {
            CtOp::Input { .. } => {
                return Err(ExecError::Malformed {
                    index,
                    op,
                    what: "an input is moved, not computed".into(),
                })
            }
            CtOp::Rotate { x, steps, .. } => {
                counts.rotations += 1;
                let xv = get(x)?;
                let members = &self.flow.followers[index];
                let windowed = self
                    .lazy
                    .as_ref()
                    .is_some_and(|l| !l.window.needs[index].is_empty());
                if windowed {
                    let mut ks = vec![steps];
                    for &j in members {
                        if let CtOp::Rotate { steps: s, .. } = plan.instrs[j].op {
                            ks.push(s);
                        }
                    }
                    let mut rs = rotate_hoisted_with(eval, window, xv, &ks).map_err(wrap)?;
                    let first = rs.remove(0);
                    if !members.is_empty() {
                        hoisted = members.iter().copied().zip(rs).collect();
                        counts.hoisted_rotations += 1;
                    }
                    first
                } else if members.is_empty() {
                    eval.rotate(xv, steps).map_err(wrap)?
                } else {
                    let mut ks = vec![steps];
                    for &j in members {
                        if let CtOp::Rotate { steps: s, .. } = plan.instrs[j].op {
                            ks.push(s);
                        }
                    }
                    let mut rs = eval.rotate_hoisted(xv, &ks).map_err(wrap)?;
                    let first = rs.remove(0);
                    hoisted = members.iter().copied().zip(rs).collect();
                    counts.hoisted_rotations += 1;
                    first
                }
            }
            CtOp::Conjugate { x } => eval.conjugate(get(x)?).map_err(wrap)?,
            CtOp::Add { a, b } | CtOp::Sub { a, b } if in_place => {
                let mut r = take(a)?;
                add_aligned_assign(eval, &ins.op, &mut r, get(b)?, &mut counts).map_err(wrap)?;
                r
            }
            CtOp::Add { a, b } | CtOp::Sub { a, b } => {
                add_aligned(eval, &ins.op, get(a)?, get(b)?, &mut counts).map_err(wrap)?
            }
            CtOp::Neg { x } => {
                let mut r = take(x)?;
                eval.neg_assign(&mut r).map_err(wrap)?;
                r
            }
            CtOp::AddPlain { x, c } | CtOp::MulPlain { x, c, .. } => {
                let key = owned_key.or_else(|| self.plain_key(index, ins, values));
                let key = key.ok_or_else(|| ExecError::Malformed {
                    index,
                    op,
                    what: format!("operand of constant {c} is undefined"),
                })?;
                let pt = cache.get(&key).ok_or_else(|| ExecError::Malformed {
                    index,
                    op,
                    what: format!("constant {c} was not encoded before its use"),
                })?;
                if matches!(ins.op, CtOp::AddPlain { .. }) {
                    let mut r = take(x)?;
                    eval.add_plain_assign(&mut r, pt).map_err(wrap)?;
                    r
                } else if in_place {
                    let mut r = take(x)?;
                    eval.mul_plain_assign(&mut r, pt).map_err(wrap)?;
                    r
                } else {
                    // Into fresh limbs: no copy of x first.
                    eval.mul_plain(get(x)?, pt).map_err(wrap)?
                }
            }
            CtOp::AddConst { x, value } => {
                let mut r = take(x)?;
                eval.add_const_assign(&mut r, Complex64::new(value, 0.0))
                    .map_err(wrap)?;
                r
            }
            CtOp::MulConst {
                x,
                value,
                pt_log_scale,
            } => {
                let xv = get(x)?;
                let scale = self.product_scale(index, ins, xv.scale(), pt_log_scale);
                eval.mul_const_with_scale(xv, Complex64::new(value, 0.0), scale)
                    .map_err(wrap)?
            }
            CtOp::MulCt { a, b } => eval.mul_no_relin(get(a)?, get(b)?).map_err(wrap)?,
            CtOp::Relinearize { x } => {
                let mut r = take(x)?;
                eval.relinearize_assign(&mut r).map_err(wrap)?;
                r
            }
            CtOp::Rescale { x } => eval.rescale(get(x)?).map_err(wrap)?,
            CtOp::DropLevel { x, levels } => {
                let xv = get(x)?;
                let to = xv.level().checked_sub(levels as usize).ok_or_else(|| {
                    wrap(RuntimeError::LevelTooLow {
                        op: "drop_level",
                        level: xv.level(),
                        needed: levels as usize,
                    })
                })?;
                eval.drop_level(xv, to).map_err(wrap)?
            }
            CtOp::Bootstrap { x, .. } if self.pairing().partner(index).is_some() => {
                let (Engine::Bootstrapping(b), Some(set), Some(second)) =
                    (engine, &self.bootstraps, self.pairing().partner(index))
                else {
                    return Err(ExecError::BootstrapUnsupported {
                        index,
                        node: node_label(plan, ins),
                    });
                };
                let (r, other) =
                    self.bootstrap_pair(b, set, index, x, second, values, &mut counts)?;
                paired = Some((second, other));
                r
            }
            CtOp::Bootstrap { x, slots } => match (engine, &self.bootstraps) {
                (Engine::Bootstrapping(b), Some(set)) => {
                    // Out at the circuit's output level and the default scale, which is what the
                    // compiler states for a bootstrap (and what `exact_product_scales` assumes);
                    // the check below holds it to that. `slots`: the circuit of that many slots
                    // (a sparse-slot bootstrap of a short-period value), else the full one.
                    let refreshed = set.bootstrap(b, get(x)?, slots).map_err(|e| match e {
                        ExecError::Runtime(r) => wrap(r),
                        other => other,
                    })?;
                    counts.bootstraps += 1;
                    refreshed
                }
                _ => {
                    return Err(ExecError::BootstrapUnsupported {
                        index,
                        node: node_label(plan, ins),
                    })
                }
            },
        };
        self.check(index, ins, &result)?;
        Ok(Step {
            index,
            seconds: started.elapsed().as_secs_f64(),
            result,
            hoisted,
            paired,
            counts,
        })
    }

    /// A pair's lead (`index`, reading `x`) and its second (`second`) refreshed by one paired
    /// bootstrap; the second's result is checked against the plan here, the lead's by the caller.
    /// The pairs are found with equal plan scales (or an input above level 0, which the paired
    /// bootstrap aligns with a product and a rescale): two level-0 inputs whose true scales drifted
    /// apart (nominally equal) have the second relabelled onto the lead's, as an addition's
    /// operands are (`aligned_to`, counted in `scale_alignments`).
    #[allow(
        clippy::too_many_arguments,
        reason = "the pair, the stored values and the step's counters"
    )]
    fn bootstrap_pair(
        &self,
        boot: &Bootstrapper,
        set: &PlanBootstraps,
        index: usize,
        x: CtId,
        second: usize,
        values: &HashMap<CtId, Ciphertext>,
        counts: &mut StepCounts,
    ) -> Result<(Ciphertext, Ciphertext), ExecError> {
        let plan = self.plan;
        let ins = &plan.instrs[index];
        let other = &plan.instrs[second];
        let CtOp::Bootstrap { x: y, .. } = other.op else {
            return Err(ExecError::Malformed {
                index: second,
                op: other.op.name(),
                what: "a bootstrap pair's second is not a bootstrap".into(),
            });
        };
        let xa = live_value(values, x, index, ins.op.name())?;
        let xb = live_value(values, y, second, other.op.name())?;
        let relabelled;
        let xb = if xa.level() == 0 && xb.level() == 0 && xa.scale() != xb.scale() {
            let mut c = xb.clone();
            let rel = (xa.scale() / xb.scale() - 1.0).abs();
            if rel > 1e-12 {
                counts.scale_alignments += 1;
                counts.max_alignment_rel = counts.max_alignment_rel.max(rel);
            }
            boot.evaluator()
                .set_scale(&mut c, xa.scale())
                .map_err(|source| ExecError::Instr {
                    index: second,
                    op: other.op.name(),
                    node: node_label(plan, other),
                    source,
                })?;
            relabelled = c;
            &relabelled
        } else {
            xb
        };
        let (ra, rb) = set.bootstrap_pair(boot, xa, xb).map_err(|e| match e {
            ExecError::Runtime(source) => ExecError::Instr {
                index,
                op: ins.op.name(),
                node: node_label(plan, ins),
                source,
            },
            other => other,
        })?;
        self.check(second, other, &rb)?;
        counts.bootstraps += 2;
        counts.paired_bootstraps += 1;
        Ok((ra, rb))
    }

    /// The scale of a plaintext or constant factor: the one the scale pre-pass chose, else the one that
    /// puts the product exactly on the plan's scale (else the nominal 2^pt_log_scale if that is below 1).
    fn product_scale(&self, index: usize, _ins: &Instr, x_scale: f64, pt_log_scale: f64) -> f64 {
        let scales = if self.pair_bootstraps && !self.pairs.shifts.is_empty() {
            &self.paired_product_scales
        } else {
            &self.product_scales
        };
        if let Some(&s) = scales.get(&index) {
            return s;
        }
        nominal_product_scale(self.label(index), x_scale, pt_log_scale)
    }

    /// The cache key of the plaintext `ins` (instruction `index`) needs, if its operand is defined.
    fn plain_key(
        &self,
        index: usize,
        ins: &Instr,
        values: &HashMap<CtId, Ciphertext>,
    ) -> Option<PtKey> {
        match ins.op {
            CtOp::AddPlain { x, .. } | CtOp::MulPlain { x, .. } => {
                values.get(&x).map(|xv| self.plain_key_for(index, ins, xv))
            }
            _ => None,
        }
    }

    /// The cache key of the plaintext of `ins` (an `AddPlain` or `MulPlain`) on the operand `xv`.
    fn plain_key_for(&self, index: usize, ins: &Instr, xv: &Ciphertext) -> PtKey {
        match ins.op {
            CtOp::MulPlain {
                c, pt_log_scale, ..
            } => {
                let s = self.product_scale(index, ins, xv.scale(), pt_log_scale);
                (c, xv.level(), s.to_bits())
            }
            CtOp::AddPlain { c, .. } => (c, xv.level(), xv.scale().to_bits()),
            _ => (PtId(u32::MAX), usize::MAX, 0),
        }
    }

    /// Takes out of the stored values the operand instruction `index` can update in place: one it
    /// reads once, that no other instruction still to run reads and that the plan frees after it (so
    /// nothing can see the change). Only for ops with an in-place form (relinearisation, additions into
    /// their left operand, plaintext and constant additions, plaintext products, negation), and not
    /// when fusion is off (`set_fusion(false)`: every instruction on copies, for comparisons).
    fn take_dying(
        &self,
        flow: &Dataflow,
        state: &mut RunState,
        index: usize,
    ) -> Option<Ciphertext> {
        if !self.fuse || flow.fusion.role[index] != crate::exec::fusion::Role::Alone {
            return None;
        }
        let ins = &self.plan.instrs[index];
        let v = match ins.op {
            CtOp::Relinearize { x }
            | CtOp::AddPlain { x, .. }
            | CtOp::MulPlain { x, .. }
            | CtOp::AddConst { x, .. }
            | CtOp::Neg { x } => x,
            CtOp::Add { a, .. } | CtOp::Sub { a, .. } => a,
            _ => return None,
        };
        let reads_once = flow.reads[index].iter().filter(|&&r| r == v).count() == 1;
        let last_reader = state.remaining_uses.get(&v) == Some(&1);
        let freed = ins.free_after.contains(&v) || state.free_due.contains(&v);
        if !(reads_once && last_reader && freed) {
            return None;
        }
        let ct = state.values.remove(&v)?;
        state.taken.insert(v, ct_bytes(&ct));
        Some(ct)
    }
    /// The cache keys of the plaintexts instruction `index` needs when it runs (those of its defined
    /// operands): its own, none for a fused sum's member, every product's for a fused sum's root.
    fn plain_keys(
        &self,
        flow: &Dataflow,
        index: usize,
        values: &HashMap<CtId, Ciphertext>,
    ) -> Vec<PtKey> {
        let plan = self.plan;
        if flow.fusion.is_member(index) {
            return Vec::new();
        }
        match flow.fusion.sum_at(index) {
            Some(sum) => sum
                .leaves
                .iter()
                .filter_map(|&l| self.plain_key(l, &plan.instrs[l], values))
                .collect(),
            None => self
                .plain_key(index, &plan.instrs[index], values)
                .into_iter()
                .collect(),
        }
    }

    /// A fused sum (`exec::fusion`) at its root: sum_t x_t * pt_t in one multiply-accumulate, the same
    /// ciphertext as the products and additions one by one, bit for bit: the limbs because the
    /// arithmetic is exact modulo each prime, the scale because it is replayed with the unfused run's
    /// f64 operations (a product's scale is x's times the plaintext's; an addition keeps its left
    /// operand's and relabels the right one where they drifted apart, which only changes the label, and
    /// is counted as it is unfused). Every member is checked against the plan's level and its replayed
    /// scale (the root by the caller). Operands the kernel does not take (a degree-2 product, limbs
    /// not in NTT form, another parameter set) go through the instructions one by one instead, whose
    /// evaluator checks then say what is wrong.
    fn fused_sum(
        &self,
        eval: &Evaluator,
        sum: &FusedSum,
        values: &HashMap<CtId, Ciphertext>,
        cache: &HashMap<PtKey, Plaintext>,
        counts: &mut StepCounts,
    ) -> Result<Ciphertext, ExecError> {
        let plan = self.plan;
        let mut xs: Vec<&Ciphertext> = Vec::with_capacity(sum.leaves.len());
        let mut pts: Vec<&Plaintext> = Vec::with_capacity(sum.leaves.len());
        for &l in &sum.leaves {
            let ins = &plan.instrs[l];
            let op = ins.op.name();
            let CtOp::MulPlain { x, c, .. } = ins.op else {
                return Err(ExecError::Malformed {
                    index: l,
                    op,
                    what: "a fused sum's leaf is not a plaintext product".into(),
                });
            };
            let xv = live_value(values, x, l, op)?;
            let pt = self
                .plain_key(l, ins, values)
                .and_then(|k| cache.get(&k))
                .ok_or_else(|| ExecError::Malformed {
                    index: l,
                    op,
                    what: format!("constant {c} was not encoded before its use"),
                })?;
            xs.push(xv);
            pts.push(pt);
        }
        let (Some(x0), Some(p0)) = (xs.first(), pts.first()) else {
            return Err(ExecError::Malformed {
                index: sum.root(),
                op: "add",
                what: "a fused sum without products".into(),
            });
        };
        let level = x0.level;
        let fingerprint = self.params.fingerprint();
        let fusable = xs.iter().zip(&pts).all(|(x, p)| {
            x.level == level
                && p.level == level
                && x.slots == x0.slots
                && p.slots == x.slots
                && x.fingerprint == fingerprint
                && x.polys.len() == 2
                && x.polys
                    .iter()
                    .all(|q| q.q_len() == level + 1 && q.p_len() == 0 && q.form() == Form::Ntt)
                && p.poly.q_len() == level + 1
                && p.poly.p_len() == 0
                && p.poly.form() == Form::Ntt
        });
        if !fusable {
            counts.fused_fallbacks += 1;
            return self.sum_one_by_one(eval, sum, values, cache, counts);
        }
        // The scales the unfused run would give each member, in plan order.
        let mut scales: HashMap<CtId, f64> = HashMap::new();
        for (&l, (x, p)) in sum.leaves.iter().zip(xs.iter().zip(&pts)) {
            scales.insert(plan.instrs[l].out, x.scale * p.scale);
        }
        let mut scale = x0.scale * p0.scale;
        for &a in &sum.adds {
            let ins = &plan.instrs[a];
            let CtOp::Add { a: left, b: right } = ins.op else {
                continue;
            };
            let (Some(&sa), Some(&sb)) = (scales.get(&left), scales.get(&right)) else {
                return Err(ExecError::Malformed {
                    index: a,
                    op: ins.op.name(),
                    what: "a fused sum's addition reads a value outside its tree".into(),
                });
            };
            if sa != sb {
                let rel = (sa / sb - 1.0).abs();
                if rel > 1e-12 {
                    counts.scale_alignments += 1;
                    counts.max_alignment_rel = counts.max_alignment_rel.max(rel);
                }
            }
            scales.insert(ins.out, sa);
            scale = sa;
        }
        let n = self.params.n();
        let mut o0 = RnsPoly::pooled_uninit(n, level + 1, 0, Form::Ntt);
        let mut o1 = RnsPoly::pooled_uninit(n, level + 1, 0, Form::Ntt);
        let pt_polys: Vec<&RnsPoly> = pts.iter().map(|p| &p.poly).collect();
        let c0: Vec<&RnsPoly> = xs.iter().map(|x| &x.polys[0]).collect();
        let c1: Vec<&RnsPoly> = xs.iter().map(|x| &x.polys[1]).collect();
        crate::ring::accumulate::accumulate_pair_blocks(
            self.params.ring(),
            &pt_polys,
            &c0,
            &c1,
            level + 1,
            &mut o0,
            &mut o1,
        );
        for m in sum.members() {
            let ins = &plan.instrs[m];
            let s = scales.get(&ins.out).copied().unwrap_or(scale);
            self.check_at(m, ins, level, s)?;
        }
        counts.fused_sums += 1;
        counts.fused_products += sum.leaves.len();
        Ok(Ciphertext {
            polys: vec![o0, o1],
            level,
            scale,
            slots: x0.slots,
            fingerprint: x0.fingerprint,
        })
    }

    /// A fused product (`exec::fusion::FusedProduct`) at its rescale: the tensor of a and b plus the
    /// addend, relinearised and rescaled by one key switch whose ModDown also divides by q_l
    /// (`Evaluator::mul_relin_rescale_labelled`). The scales are the unfused run's f64 operations (the
    /// product's a.scale * b.scale; an addition keeps its left operand's and relabels the right one,
    /// counted as unfused; the rescale divides by q_l), and every member is checked against the plan at
    /// its level and replayed scale (the root by the caller). Operands the fused kernel does not take
    /// (a degree-2 operand, levels that differ, level 0) go through the instructions one by one,
    /// whose evaluator checks then say what is wrong.
    fn fused_product(
        &self,
        eval: &Evaluator,
        p: &crate::exec::fusion::FusedProduct,
        values: &HashMap<CtId, Ciphertext>,
        counts: &mut StepCounts,
    ) -> Result<Ciphertext, ExecError> {
        let plan = self.plan;
        let get =
            |index: usize, v: CtId| live_value(values, v, index, plan.instrs[index].op.name());
        let malformed = |index: usize, what: &str| ExecError::Malformed {
            index,
            op: plan.instrs[index].op.name(),
            what: what.into(),
        };
        let CtOp::MulCt { a, b } = plan.instrs[p.mul].op else {
            return Err(malformed(
                p.mul,
                "a fused product's head is not a ciphertext product",
            ));
        };
        let (av, bv) = (get(p.mul, a)?, get(p.mul, b)?);
        let relinearised = plan.instrs[p.relin].out;
        // The addend, and whether the product is the addition's left operand (whose scale it keeps).
        let addend = match p.add {
            None => None,
            Some(k) => {
                let CtOp::Add { a: l, b: r } = plan.instrs[k].op else {
                    return Err(malformed(k, "a fused product's addition is not an Add"));
                };
                let (other, product_left) = if l == relinearised {
                    (r, true)
                } else {
                    (l, false)
                };
                Some((k, get(k, other)?, product_left))
            }
        };
        let level = av.level();
        let fusable = bv.level() == level
            && level >= 1
            && av.polys.len() == 2
            && bv.polys.len() == 2
            && av.slots == bv.slots
            && addend.as_ref().is_none_or(|(_, d, _)| {
                d.level() == level && d.polys.len() == 2 && d.slots == av.slots
            })
            && self.params.moddown_rescale(level).is_some();
        if !fusable {
            counts.fused_fallbacks += 1;
            return self.product_one_by_one(eval, p, values, counts);
        }
        let product_scale = av.scale() * bv.scale();
        self.check_at(p.mul, &plan.instrs[p.mul], level, product_scale)?;
        self.check_at(p.relin, &plan.instrs[p.relin], level, product_scale)?;
        let mut sum_scale = product_scale;
        if let Some((k, d, product_left)) = &addend {
            let (left, right) = if *product_left {
                (product_scale, d.scale())
            } else {
                (d.scale(), product_scale)
            };
            // As `aligned_to` counts a relabelling.
            if left != right {
                let rel = (left / right - 1.0).abs();
                if rel > 1e-12 {
                    counts.scale_alignments += 1;
                    counts.max_alignment_rel = counts.max_alignment_rel.max(rel);
                }
            }
            sum_scale = left;
            self.check_at(*k, &plan.instrs[*k], level, sum_scale)?;
        }
        let rescale = &plan.instrs[p.rescale];
        let wrap = |source: RuntimeError| ExecError::Instr {
            index: p.rescale,
            op: rescale.op.name(),
            node: node_label(plan, rescale),
            source,
        };
        let r = eval
            .mul_relin_rescale_labelled(av, bv, addend.as_ref().map(|(_, d, _)| *d), sum_scale)
            .map_err(wrap)?;
        counts.fused_mul_rescales += 1;
        Ok(r)
    }

    /// A fused product's instructions one by one, as the unfused run does them (each checked; the root
    /// by the caller).
    fn product_one_by_one(
        &self,
        eval: &Evaluator,
        p: &crate::exec::fusion::FusedProduct,
        values: &HashMap<CtId, Ciphertext>,
        counts: &mut StepCounts,
    ) -> Result<Ciphertext, ExecError> {
        let plan = self.plan;
        let mut current: Option<Ciphertext> = None;
        let mut order = p.members();
        order.push(p.rescale);
        for index in order {
            let ins = &plan.instrs[index];
            let op = ins.op.name();
            let wrap = |source: RuntimeError| ExecError::Instr {
                index,
                op,
                node: node_label(plan, ins),
                source,
            };
            let get = |v: CtId| live_value(values, v, index, op);
            let missing = || ExecError::Malformed {
                index,
                op,
                what: "a fused product's chain is broken".into(),
            };
            let r = match (ins.op.clone(), current.take()) {
                (CtOp::MulCt { a, b }, None) => {
                    eval.mul_no_relin(get(a)?, get(b)?).map_err(wrap)?
                }
                (CtOp::Relinearize { .. }, Some(mut t)) => {
                    eval.relinearize_assign(&mut t).map_err(wrap)?;
                    t
                }
                (CtOp::Add { a, b }, Some(t)) => {
                    let relinearised = plan.instrs[p.relin].out;
                    if a == relinearised {
                        add_aligned(eval, &ins.op, &t, get(b)?, counts).map_err(wrap)?
                    } else {
                        add_aligned(eval, &ins.op, get(a)?, &t, counts).map_err(wrap)?
                    }
                }
                (CtOp::Rescale { .. }, Some(t)) => eval.rescale(&t).map_err(wrap)?,
                _ => return Err(missing()),
            };
            if index != p.rescale {
                self.check(index, ins, &r)?;
            }
            current = Some(r);
        }
        current.ok_or_else(|| ExecError::Malformed {
            index: p.rescale,
            op: "rescale",
            what: "a fused product without its rescale".into(),
        })
    }

    /// A fused sum's instructions one by one, as the unfused run does them (each checked; the root by
    /// the caller).
    fn sum_one_by_one(
        &self,
        eval: &Evaluator,
        sum: &FusedSum,
        values: &HashMap<CtId, Ciphertext>,
        cache: &HashMap<PtKey, Plaintext>,
        counts: &mut StepCounts,
    ) -> Result<Ciphertext, ExecError> {
        let plan = self.plan;
        let mut order: Vec<usize> = sum.leaves.iter().chain(&sum.adds).copied().collect();
        order.sort_unstable();
        let mut local: HashMap<CtId, Ciphertext> = HashMap::new();
        let mut last = None;
        for index in order {
            let ins = &plan.instrs[index];
            let op = ins.op.name();
            let wrap = |source: RuntimeError| ExecError::Instr {
                index,
                op,
                node: node_label(plan, ins),
                source,
            };
            let missing = |v: CtId| ExecError::Malformed {
                index,
                op,
                what: format!("value {v} is used before it is defined or after it was freed"),
            };
            let r = match ins.op {
                CtOp::MulPlain { x, c, .. } => {
                    let xv = values.get(&x).ok_or_else(|| missing(x))?;
                    let pt = self
                        .plain_key(index, ins, values)
                        .and_then(|k| cache.get(&k))
                        .ok_or_else(|| ExecError::Malformed {
                            index,
                            op,
                            what: format!("constant {c} was not encoded before its use"),
                        })?;
                    eval.mul_plain(xv, pt).map_err(wrap)?
                }
                CtOp::Add { a, b } => {
                    let av = local.remove(&a).ok_or_else(|| missing(a))?;
                    let bv = local.remove(&b).ok_or_else(|| missing(b))?;
                    add_aligned(eval, &ins.op, &av, &bv, counts).map_err(wrap)?
                }
                _ => {
                    return Err(ExecError::Malformed {
                        index,
                        op,
                        what: "a fused sum holds only plaintext products and additions".into(),
                    })
                }
            };
            if index != sum.root() {
                self.check(index, ins, &r)?;
                local.insert(ins.out, r);
            } else {
                last = Some(r);
            }
        }
        last.ok_or_else(|| ExecError::Malformed {
            index: sum.root(),
            op: "add",
            what: "a fused sum without its root".into(),
        })
    }

    /// The step check: level exact, log2(scale) within tolerance of the plan's.
    fn check(&self, index: usize, ins: &Instr, ct: &Ciphertext) -> Result<(), ExecError> {
        self.check_at(index, ins, ct.level(), ct.scale())
    }

    /// The step check of a value of `level` and `scale` (for a fused sum's members, whose values are
    /// never formed).
    fn check_at(
        &self,
        index: usize,
        ins: &Instr,
        level: usize,
        scale: f64,
    ) -> Result<(), ExecError> {
        let log_scale = scale.log2();
        let label = self.label(index);
        let tolerance = self.log_scale_tolerance(label);
        if level != ins.level as usize || (log_scale - label).abs() > tolerance {
            return Err(ExecError::Diverged {
                index,
                op: ins.op.name(),
                node: node_label(self.plan, ins),
                plan_level: ins.level,
                plan_log_scale: label,
                level,
                log_scale,
                tolerance,
            });
        }
        Ok(())
    }
}

/// b relabelled onto a's true scale when the two drifted apart at the same level (nominally equal
/// scales: the value changes by the ratio, at most the drift budget); b itself otherwise.
fn aligned_to<'b>(
    eval: &Evaluator,
    av: &Ciphertext,
    bv: &'b Ciphertext,
    counts: &mut StepCounts,
) -> Result<std::borrow::Cow<'b, Ciphertext>, RuntimeError> {
    if av.scale() == bv.scale() || av.level() != bv.level() {
        return Ok(std::borrow::Cow::Borrowed(bv));
    }
    let rel = (av.scale() / bv.scale() - 1.0).abs();
    if rel > 1e-12 {
        counts.scale_alignments += 1;
        counts.max_alignment_rel = counts.max_alignment_rel.max(rel);
    }
    let mut b2 = bv.clone();
    eval.set_scale(&mut b2, av.scale())?;
    Ok(std::borrow::Cow::Owned(b2))
}

/// a + b or a - b (`op`), b aligned onto a's scale (`aligned_to`).
fn add_aligned(
    eval: &Evaluator,
    op: &CtOp,
    av: &Ciphertext,
    bv: &Ciphertext,
    counts: &mut StepCounts,
) -> Result<Ciphertext, RuntimeError> {
    let bv = aligned_to(eval, av, bv, counts)?;
    if matches!(op, CtOp::Add { .. }) {
        eval.add(av, &bv)
    } else {
        eval.sub(av, &bv)
    }
}

/// `add_aligned` into a (owned: the plan frees it here).
fn add_aligned_assign(
    eval: &Evaluator,
    op: &CtOp,
    av: &mut Ciphertext,
    bv: &Ciphertext,
    counts: &mut StepCounts,
) -> Result<(), RuntimeError> {
    let bv = aligned_to(eval, av, bv, counts)?;
    if matches!(op, CtOp::Add { .. }) {
        eval.add_assign(av, &bv)
    } else {
        eval.sub_assign(av, &bv)
    }
}

/// Refuses parameters that are not the plan's.
fn check_params(plan: &Plan, params: &Parameters) -> Result<(), ExecError> {
    if params.literal() != &plan.params {
        return Err(ExecError::Inputs {
            what: "the CKKS parameters given to the executor are not the plan's".into(),
        });
    }
    if params.slots() < plan.slots && plan.slots > params.max_slots() {
        return Err(ExecError::Inputs {
            what: format!(
                "the plan uses {} slots, the parameters hold at most {}",
                plan.slots,
                params.max_slots()
            ),
        });
    }
    Ok(())
}

fn first_bootstrap(plan: &Plan) -> Option<usize> {
    plan.instrs
        .iter()
        .position(|i| matches!(i.op, CtOp::Bootstrap { .. }))
}

/// The factor scale that puts a product exactly on the plan's stated scale.
fn nominal_product_scale(log_scale: f64, x_scale: f64, pt_log_scale: f64) -> f64 {
    let exact = log_scale.exp2() / x_scale;
    if exact.is_finite() && exact >= 1.0 {
        exact
    } else {
        pt_log_scale.exp2()
    }
}

/// A scale pre-pass with the actual primes (the same f64 operations as the evaluator, so the results are
/// bit-identical to the ciphertexts' scales). Each plaintext/constant product first targets the plan's
/// nominal scale; when an addition then meets two different true scales, the factor scale of the
/// product feeding one operand through a chain of single-use, scale-linear ops (rotations, negation,
/// conjugation, relinearisation, rescaling, level drops, plaintext/constant additions) is corrected so
/// that both agree exactly, instead of relabelling the operand at run time (which changes its value).
pub fn exact_product_scales(plan: &Plan, params: &Parameters) -> HashMap<usize, f64> {
    exact_product_scales_with(plan, params, &|i| plan.instrs[i].log_scale)
}

/// [`exact_product_scales`] with the plan's log2 scale of each instruction given by `label` (the
/// plan's own, or lowered for a bootstrap pair).
fn exact_product_scales_with(
    plan: &Plan,
    params: &Parameters,
    label: &dyn Fn(usize) -> f64,
) -> HashMap<usize, f64> {
    let q = params.q();
    let mut uses: HashMap<CtId, usize> = HashMap::new();
    for ins in &plan.instrs {
        for v in ins.op.operands() {
            *uses.entry(v).or_default() += 1;
        }
    }
    for sig in plan
        .outputs
        .iter()
        .chain(plan.blocks.iter().map(|b| &b.tensor))
    {
        for c in &sig.cts {
            *uses.entry(c.value).or_default() += 1;
        }
    }
    let mut def: HashMap<CtId, usize> = HashMap::new();
    let mut scale: HashMap<CtId, f64> = HashMap::new();
    let mut factor: HashMap<usize, f64> = HashMap::new();
    // The instructions of the single-use tree of scale-linear ops and additions that defines `v`, if all
    // its leaves are plaintext/constant products (whose factor scales can then be corrected together).
    let adjustable_tree =
        |v: CtId, def: &HashMap<CtId, usize>, uses: &HashMap<CtId, usize>| -> Option<Vec<usize>> {
            let mut stack = vec![v];
            let mut members = Vec::new();
            while let Some(cur) = stack.pop() {
                if uses.get(&cur).copied().unwrap_or(0) != 1 || members.len() > 4096 {
                    return None;
                }
                let d = *def.get(&cur)?;
                members.push(d);
                match plan.instrs[d].op {
                    CtOp::MulPlain { .. } | CtOp::MulConst { .. } => {}
                    CtOp::Add { a, b } | CtOp::Sub { a, b } => {
                        stack.push(a);
                        stack.push(b);
                    }
                    CtOp::Rotate { x, .. }
                    | CtOp::Neg { x }
                    | CtOp::Conjugate { x }
                    | CtOp::Relinearize { x }
                    | CtOp::Rescale { x }
                    | CtOp::DropLevel { x, .. }
                    | CtOp::AddPlain { x, .. }
                    | CtOp::AddConst { x, .. } => stack.push(x),
                    _ => return None,
                }
            }
            members.sort_unstable();
            members.dedup();
            Some(members)
        };
    for (index, ins) in plan.instrs.iter().enumerate() {
        let get = |v: CtId| scale.get(&v).copied();
        let s = match ins.op {
            CtOp::Input { input, ct } => plan
                .inputs
                .get(input as usize)
                .and_then(|sig| sig.cts.get(ct as usize))
                .map(|c| c.log_scale.exp2()),
            CtOp::MulPlain {
                x, pt_log_scale, ..
            }
            | CtOp::MulConst {
                x, pt_log_scale, ..
            } => get(x).map(|sx| {
                let p = nominal_product_scale(label(index), sx, pt_log_scale);
                factor.insert(index, p);
                sx * p
            }),
            CtOp::MulCt { a, b } => get(a).zip(get(b)).map(|(x, y)| x * y),
            CtOp::Rescale { x } => {
                get(x).and_then(|sx| q.get(ins.level as usize + 1).map(|&ql| sx / ql as f64))
            }
            CtOp::Add { a, b } | CtOp::Sub { a, b } => match (get(a), get(b)) {
                (Some(sa), Some(sb)) if sa != sb => {
                    // Both operands adjustable: both onto the plan's nominal scale. Moving one onto the
                    // other's drifted scale instead was measured worse at N = 2^16: the drift then
                    // propagates into the next squarings, which double it each time.
                    let nominal = label(index).exp2();
                    let corrections: Vec<(Vec<usize>, f64)> = match (
                        adjustable_tree(a, &def, &uses),
                        adjustable_tree(b, &def, &uses),
                    ) {
                        (Some(ta), Some(tb)) => vec![(ta, nominal / sa), (tb, nominal / sb)],
                        _ => Vec::new(),
                    };
                    let feasible = corrections.iter().all(|(members, f)| {
                        members
                            .iter()
                            .filter_map(|i| factor.get(i))
                            .all(|p| p * f >= 1.0)
                    });
                    if feasible {
                        for (members, f) in corrections {
                            for i in &members {
                                if let Some(p) = factor.get_mut(i) {
                                    *p *= f;
                                }
                            }
                            // Recompute exactly as the evaluator will, in schedule order.
                            for i in members {
                                recompute(plan, q, i, &factor, &mut scale);
                            }
                        }
                    }
                    get_now(&scale, a)
                }
                (Some(sa), _) => Some(sa),
                _ => None,
            },
            CtOp::Bootstrap { .. } => Some(params.default_scale()),
            CtOp::Rotate { x, .. }
            | CtOp::Conjugate { x }
            | CtOp::Neg { x }
            | CtOp::AddPlain { x, .. }
            | CtOp::AddConst { x, .. }
            | CtOp::Relinearize { x }
            | CtOp::DropLevel { x, .. } => get(x),
        };
        def.insert(ins.out, index);
        if let Some(s) = s {
            scale.insert(ins.out, s);
        }
    }
    factor
}

fn get_now(scale: &HashMap<CtId, f64>, v: CtId) -> Option<f64> {
    scale.get(&v).copied()
}

/// Recomputes the scale of instruction `i`'s value from its operands' with the evaluator's f64
/// operations (so that corrected scales are bit-identical to what the run produces).
fn recompute(
    plan: &Plan,
    q: &[u64],
    i: usize,
    factor: &HashMap<usize, f64>,
    scale: &mut HashMap<CtId, f64>,
) {
    let ins = &plan.instrs[i];
    let new = match ins.op {
        CtOp::MulPlain { x, .. } | CtOp::MulConst { x, .. } => {
            scale.get(&x).zip(factor.get(&i)).map(|(sx, p)| sx * p)
        }
        CtOp::Rescale { x } => scale
            .get(&x)
            .zip(q.get(ins.level as usize + 1))
            .map(|(sx, &ql)| sx / ql as f64),
        CtOp::Add { a, .. } | CtOp::Sub { a, .. } => scale.get(&a).copied(),
        CtOp::Rotate { x, .. }
        | CtOp::Neg { x }
        | CtOp::Conjugate { x }
        | CtOp::Relinearize { x }
        | CtOp::DropLevel { x, .. }
        | CtOp::AddPlain { x, .. }
        | CtOp::AddConst { x, .. } => scale.get(&x).copied(),
        _ => None,
    };
    if let Some(new) = new {
        scale.insert(ins.out, new);
    }
}

/// The live value `v` read by instruction `index` (`op`), or the error that names the use of a value
/// not yet defined or already freed (a malformed plan or a liveness bug).
fn live_value<'v>(
    values: &'v HashMap<CtId, Ciphertext>,
    v: CtId,
    index: usize,
    op: &'static str,
) -> Result<&'v Ciphertext, ExecError> {
    values.get(&v).ok_or_else(|| ExecError::Malformed {
        index,
        op,
        what: format!("value {v} is used before it is defined or after it was freed"),
    })
}
