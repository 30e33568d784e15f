//! Encrypted inference in one process (`fhec infer MODEL.onnx|PLAN --input FRAMES.npy` without
//! `--plaintext`): compile (for a model) or load (for a plan), generate keys, then per frame encrypt, run
//! on the server side with the evaluation keys only, decrypt, and compare with the reference interpreter,
//! block by block. Also holds the helpers the split commands (`keygen`, `encrypt`, `run`, `decrypt`)
//! share: plan loading, parameters, progress bars, atomic writes.

use std::path::{Path, PathBuf};
use std::time::Instant;

use fhec_compiler::{compile, fingerprint, CompileError, CompileOptions, ConvStrategy, ReluMethod};
use fhec_ir::ckks_params::{AllowInsecure, CkksParamsLiteral};
use fhec_ir::plan::{binary, Plan};
use fhec_ir::{Graph, Tensor};
use fhec_runtime::ckks::Parameters;
use fhec_runtime::exec::files::{temporary_path, EvalKeyFile, EvalKeysWriter, KeySetId};
use fhec_runtime::exec::{
    bootstrap_declaration, encrypt_inputs, generate_keys_with, key_counts, key_memory,
    progress_bar, ClientKeys, ExecError, ExecOptions, ExecStats, KeyCounts, KeyMemory, OpSeconds,
    PeakSnapshot, PlanDecryptor, PlanExecutor, ProgressBar, Schedule,
};
use serde::Serialize;

use crate::error::CliError;

/// The preset `infer MODEL.onnx` compiles for (the compiler CLI's default, 128-bit secure).
pub const DEFAULT_PRESET: &str = "N16_L30";

/// Turns an executor/runtime error into the CLI's input error (exit code 2).
pub fn exec_err(e: ExecError) -> CliError {
    CliError::Usage(e.to_string())
}

/// Reads a plan (binary or JSON) and verifies it.
pub fn load_plan(path: &Path) -> Result<Plan, CliError> {
    let shown = path.display();
    let bytes = std::fs::read(path)
        .map_err(|e| CliError::Usage(format!("{shown}: cannot read the plan: {e}")))?;
    let plan = binary::read_any(&bytes).map_err(|e| CliError::Usage(format!("{shown}: {e}")))?;
    fhec_ir::plan::verify(&plan).map_err(|e| CliError::Usage(format!("{shown}: {e}")))?;
    Ok(plan)
}

/// The plan's CKKS parameters; test-only insecure sets need `allow_insecure`.
pub fn plan_params(plan: &Plan, allow_insecure: bool) -> Result<Parameters, CliError> {
    let allow = if allow_insecure {
        AllowInsecure::YesForTestsOnly
    } else {
        AllowInsecure::No
    };
    Parameters::new(&plan.params, allow).map_err(|e| {
        CliError::Usage(format!(
            "{e} (the plan's parameters; test-only TEST_INSECURE_* sets need --allow-insecure)"
        ))
    })
}

/// A plan with its parameters, as the split commands (`keygen`, `encrypt`, `run`, `decrypt`) load it,
/// and the reading of key and ciphertext files bound to it.
#[derive(Debug)]
pub struct BoundPlan {
    pub plan: Plan,
    pub params: Parameters,
}

impl BoundPlan {
    /// Loads and verifies the plan; test-only parameters need `allow_insecure`.
    pub fn load(path: &Path, allow_insecure: bool) -> Result<Self, CliError> {
        let plan = load_plan(path)?;
        let params = plan_params(&plan, allow_insecure)?;
        Ok(Self { plan, params })
    }

    /// Reads the file at `path` (`what` names it in messages) and parses it with `parse`, which checks
    /// that it belongs to this plan (fingerprint, kind, checksum).
    pub fn read<T>(
        &self,
        path: &Path,
        what: &str,
        parse: impl FnOnce(&Plan, &Parameters, &[u8], &str) -> Result<T, ExecError>,
    ) -> Result<T, CliError> {
        let bytes = read_input(path, what)?;
        parse(
            &self.plan,
            &self.params,
            &bytes,
            &path.display().to_string(),
        )
        .map_err(exec_err)
    }
}

/// Reads a file the user named.
pub fn read_input(path: &Path, what: &str) -> Result<Vec<u8>, CliError> {
    std::fs::read(path)
        .map_err(|e| CliError::Usage(format!("{}: cannot read the {what}: {e}", path.display())))
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename, so that a
/// failure leaves nothing half-written.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CliError> {
    let tmp = temporary_path(path);
    std::fs::write(&tmp, bytes).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        CliError::Output(std::io::Error::new(
            e.kind(),
            format!("{}: {e}", tmp.display()),
        ))
    })?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        CliError::Output(std::io::Error::new(
            e.kind(),
            format!("{}: {e}", path.display()),
        ))
    })
}

/// Splits flat frame data into frames of the plan's first input (batch [B, ...shape] or one frame).
pub fn plan_frames(plan: &Plan, data: &Tensor, file: &str) -> Result<Vec<Vec<f64>>, CliError> {
    let [sig] = plan.inputs.as_slice() else {
        return Err(CliError::Usage(format!(
            "the plan has {} inputs; fhec encrypts plans with one input tensor",
            plan.inputs.len()
        )));
    };
    let per: usize = sig.shape.iter().product();
    if per == 0 || data.data.is_empty() || !data.data.len().is_multiple_of(per) {
        return Err(CliError::Usage(format!(
            "{file}: {} values of shape {:?} do not make frames of the plan input \"{}\" (shape {:?})",
            data.data.len(),
            data.shape,
            sig.name,
            sig.shape
        )));
    }
    Ok(data.data.chunks(per).map(<[f64]>::to_vec).collect())
}

const GIB: f64 = (1u64 << 30) as f64;

/// Refuses to run a plan whose keys cannot fit: the keys the server holds at once (the resident ones
/// plus the widest window of the plan's rotation keys) would exceed the memory the system has
/// available (MemAvailable), so the run would be killed hours in, or push others out.
pub fn check_key_memory(keys: &KeysReport) -> Result<(), CliError> {
    let Some(available) = available_memory_bytes() else {
        return Ok(());
    };
    if keys.peak_bytes > available {
        return Err(CliError::Usage(format!(
            "the plan's evaluation keys ({keys}) need {:.1} GiB at once on the server, more than the \
             {:.1} GiB of memory available; run on a machine with more memory, or compile a plan with \
             fewer distinct rotations",
            keys.peak_bytes as f64 / GIB,
            available as f64 / GIB
        )));
    }
    Ok(())
}

/// Makes the keys of one key set: the evaluation keys streamed into `eval_path` one key at a time
/// (none is held after it is written), the secret and public keys returned to the client. Returns
/// them with the key set id and the eval file's size.
pub fn write_keys(
    plan: &Plan,
    params: &Parameters,
    eval_path: &Path,
    progress: &ProgressBar,
) -> Result<(ClientKeys, KeySetId, u64), CliError> {
    // The file is created when the public key (whose seed names the key set) exists.
    let writer: std::cell::RefCell<Option<EvalKeysWriter>> = std::cell::RefCell::new(None);
    let keys = generate_keys_with(
        plan,
        params,
        Some(progress),
        &mut |public| {
            *writer.borrow_mut() = Some(EvalKeysWriter::create(
                eval_path,
                plan,
                params,
                KeySetId::of(public),
            )?);
            Ok(())
        },
        &mut |key| match writer.borrow_mut().as_mut() {
            Some(w) => w.add(key),
            None => Err(ExecError::Inputs {
                what: "an evaluation key came before the public key".into(),
            }),
        },
    )
    .map_err(exec_err)?;
    let writer = writer
        .into_inner()
        .ok_or_else(|| CliError::Usage("keygen made no public key".into()))?;
    let size = writer.finish().map_err(exec_err)?;
    let keyset = KeySetId::of(&keys.public);
    Ok((keys, keyset, size))
}

/// The summary line of a run's key loading.
pub fn key_load_line(stats: &ExecStats) -> String {
    let swaps = if stats.circuit_key_swaps > 0 {
        format!(
            "; bootstrapping keys swapped {} time(s) between circuit phases ({:.1} s)",
            stats.circuit_key_swaps, stats.circuit_key_swap_seconds
        )
    } else {
        String::new()
    };
    format!(
        "keys: {:.2} GiB resident, {} loaded at first use ({:.1} s), at most {} ({:.2} GiB) held at once, \
         {} dropped early for the window budget{swaps}",
        stats.resident_key_bytes as f64 / GIB,
        stats.key_loads,
        stats.key_load_seconds,
        stats.peak_window_keys,
        stats.peak_window_key_bytes as f64 / GIB,
        stats.key_evictions
    )
}

/// The one-line summary of where a run's time went (seconds by kind of work).
pub fn op_seconds_line(o: &OpSeconds) -> String {
    format!(
        "server time by kind: bootstraps {:.1} s, rotations {:.1} s, ct-pt mults {:.1} s, ct-ct mults \
         {:.1} s, rescales {:.1} s, additions {:.1} s, key reads {:.1} s, key swaps {:.1} s, encodes \
         {:.1} s, other {:.1} s",
        o.bootstraps,
        o.rotations,
        o.ct_pt_mults,
        o.ct_ct_mults,
        o.rescales,
        o.additions,
        o.key_reads,
        o.key_swaps,
        o.encodes,
        o.other
    )
}

/// `OpSeconds` summed over frames.
#[derive(Debug, Default)]
struct OpSecondsSum(OpSeconds);

impl OpSecondsSum {
    fn add(&mut self, o: &OpSeconds) {
        let s = &mut self.0;
        s.rotations += o.rotations;
        s.ct_ct_mults += o.ct_ct_mults;
        s.ct_pt_mults += o.ct_pt_mults;
        s.rescales += o.rescales;
        s.additions += o.additions;
        s.bootstraps += o.bootstraps;
        s.key_reads += o.key_reads;
        s.key_swaps += o.key_swaps;
        s.encodes += o.encodes;
        s.other += o.other;
    }
    /// The per-frame mean over `frames` frames.
    fn mean(&self, frames: f64) -> OpSeconds {
        let s = &self.0;
        OpSeconds {
            rotations: s.rotations / frames,
            ct_ct_mults: s.ct_ct_mults / frames,
            ct_pt_mults: s.ct_pt_mults / frames,
            rescales: s.rescales / frames,
            additions: s.additions / frames,
            bootstraps: s.bootstraps / frames,
            key_reads: s.key_reads / frames,
            key_swaps: s.key_swaps / frames,
            encodes: s.encodes / frames,
            other: s.other / frames,
        }
    }
}

/// The default of `--scratch-pool-mib` on `run` and `infer`: what the CKKS kernels' buffer pool
/// keeps between bootstraps (measured in docs/runtime.md, session 7).
pub const DEFAULT_SCRATCH_POOL_MIB: u64 = 256;

/// A directory removed (with what is in it) when dropped: infer's eval.keys between its client and
/// server sides.
struct ScratchDir(PathBuf);

impl ScratchDir {
    fn new() -> Result<Self, CliError> {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let dir = std::env::temp_dir().join(format!("fhec-infer-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| {
            CliError::Output(std::io::Error::new(
                e.kind(),
                format!("creating {}: {e}", dir.display()),
            ))
        })?;
        Ok(Self(dir))
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The bootstrapping circuits' keys as the compiler's key count takes them (the compiler cannot see
/// the runtime's types; the CLI joins the two): every circuit a plan uses (one per slot count), merged
/// as keygen makes them, each key once at the highest level any circuit uses it.
pub fn cost_keys(
    circuits: &[fhec_runtime::exec::CircuitKeyLevels],
) -> fhec_compiler::cost::BootstrapKeys {
    let level = |l: usize| u32::try_from(l).unwrap_or(u32::MAX);
    let mut merged = fhec_compiler::cost::BootstrapKeys::default();
    for levels in circuits {
        merged.merge(&fhec_compiler::cost::BootstrapKeys {
            rotations: levels
                .rotations
                .iter()
                .map(|&(k, l)| (k, level(l)))
                .collect(),
            conjugation_level: level(levels.conjugation),
            relinearization_level: level(levels.relinearization),
        });
    }
    merged
}

/// MemAvailable from /proc/meminfo, in bytes.
fn available_memory_bytes() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Peak resident set size of this process (VmHWM), in bytes.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

#[derive(Debug, Serialize)]
struct BlockReport {
    name: String,
    mae: f64,
    /// Encrypted execution time of the block, averaged over frames.
    seconds: f64,
}

#[derive(Debug, Serialize)]
struct ParamsReport {
    log_n: u32,
    log_qp: f64,
    /// 128 when the set meets the HE standard table, null for test-only sets.
    security_bits: Option<u32>,
    levels: usize,
    log_scale: u32,
    /// Bootstraps per frame.
    bootstraps: usize,
    /// Of those, the sparse-slot ones (values of few slots, refreshed by a smaller circuit).
    sparse_bootstraps: usize,
}

/// Every key the client made, by kind (`fhec keygen` prints the same).
#[derive(Debug, Serialize)]
pub struct KeysReport {
    pub total: u64,
    /// Rotation keys, the plan's and the bootstrapping circuit's.
    pub rotations: usize,
    pub bootstrap_rotations: usize,
    pub conjugation: bool,
    pub relinearization: bool,
    pub encapsulation: usize,
    /// Memory of the switching keys (level-truncated where the plan allows).
    pub bytes: u64,
    /// Of those, what the server holds at once reading them lazily: the resident keys plus the widest
    /// window of the plan's own rotation keys.
    pub peak_bytes: u64,
    pub resident_bytes: u64,
    pub peak_window_keys: usize,
}

impl KeysReport {
    pub fn new(c: &KeyCounts, m: &KeyMemory) -> Self {
        Self {
            bytes: c.bytes,
            peak_bytes: m.peak_bytes(),
            resident_bytes: m.resident_bytes,
            peak_window_keys: m.peak_window_keys,
            total: c.total(),
            rotations: c.rotations,
            bootstrap_rotations: c.bootstrap_rotations,
            conjugation: c.conjugation,
            relinearization: c.relinearization,
            encapsulation: c.encapsulation,
        }
    }
}

impl std::fmt::Display for KeysReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} keys: public, {} rotation ({} for bootstrapping)",
            self.total, self.rotations, self.bootstrap_rotations
        )?;
        if self.conjugation {
            write!(f, ", conjugation")?;
        }
        if self.relinearization {
            write!(f, ", relinearisation")?;
        }
        if self.encapsulation > 0 {
            write!(f, ", {} encapsulation", self.encapsulation)?;
        }
        write!(
            f,
            " ({:.2} GiB; the server holds {:.2} GiB at once: {:.2} GiB resident, at most {} rotation \
             keys of the plan's own)",
            self.bytes as f64 / GIB,
            self.peak_bytes as f64 / GIB,
            self.resident_bytes as f64 / GIB,
            self.peak_window_keys
        )
    }
}

#[derive(Debug, Serialize)]
struct InferReport {
    plan: String,
    /// How the executor scheduled instructions.
    schedule: String,
    keys: KeysReport,
    frames: usize,
    /// Per frame, every output's values flattened in output order.
    outputs: Vec<Vec<f64>>,
    /// The reference interpreter's outputs (f64, unencrypted).
    reference: Vec<Vec<f64>>,
    max_abs_error: f64,
    r2: Option<f64>,
    /// Wall time of the whole command (compile, keys, all frames).
    seconds: f64,
    keygen_seconds: f64,
    /// Server-side execution time per frame, averaged.
    run_seconds_per_frame: f64,
    peak_rss_bytes: Option<u64>,
    /// Server time per frame (averaged) by kind of work: rotations, ct-ct and ct-pt products,
    /// rescales, additions, bootstraps, key reads, key swaps, encodes, other (adds up to the run).
    op_seconds: OpSeconds,
    blocks: Vec<BlockReport>,
    params: ParamsReport,
    /// Executor counters of the last frame.
    run: RunReport,
}

#[derive(Debug, Default, Serialize)]
struct RunReport {
    instructions: usize,
    rotations: usize,
    hoisted_rotations: usize,
    plaintexts_encoded: usize,
    peak_live_ciphertexts: usize,
    /// Additions whose operands' true scales had drifted apart (nominally equal), and the largest
    /// relative change of a value the alignment caused.
    scale_alignments: usize,
    max_alignment_rel: f64,
    /// Memory of the live ciphertexts at most, and in the in-order run.
    peak_live_bytes: u64,
    sequential_peak_live_bytes: u64,
    /// Key liveness: the keys held all run, and the plan's rotation keys read at first use and
    /// dropped after the last (loads, seconds, the most held at once).
    resident_key_bytes: u64,
    key_loads: usize,
    key_load_seconds: f64,
    peak_window_keys: usize,
    peak_window_key_bytes: u64,
    /// Window keys dropped under `--key-window-mib` before their last use (each read again).
    key_evictions: usize,
    /// Most plaintexts (encoded constants) cached at once.
    peak_cached_plaintexts: usize,
    /// Swaps of the bootstrapping keys between circuit phases (full-slot, then sparse-slot
    /// refreshes) and their seconds; `resident_key_bytes` is the largest phase's.
    circuit_key_swaps: usize,
    circuit_key_swap_seconds: f64,
    /// Over the swaps: circuit keys kept from the outgoing phase, and read from the key file.
    circuit_keys_kept: usize,
    circuit_keys_read: usize,
    /// Multiply-accumulate trees the executor ran fused (one key switch decomposition and one
    /// ModDown per tree), the plaintext products they held, the products that fell back to one
    /// instruction at a time (also product chains run one by one), and instructions that updated a
    /// dying operand in place.
    fused_sums: usize,
    fused_products: usize,
    fused_fallbacks: usize,
    in_place_ops: usize,
    /// Ciphertext products (MulCt -> Relinearize -> [Add] -> Rescale) run as one key switch ending in
    /// the rescale.
    fused_mul_rescales: usize,
    /// Pairs of independent full-slot bootstraps run as one paired bootstrap (each pair also counts
    /// 2 in `bootstraps`).
    paired_bootstraps: usize,
    /// What the server held right after the batch in which the peak resident memory last grew
    /// (over all frames).
    peak_rss_snapshot: Option<PeakSnapshot>,
}

/// The ReLU approximation of `fhec compile`'s default (`--relu`), which `infer MODEL.onnx` uses too.
pub const DEFAULT_RELU: &str = "compg";

/// The bootstrapping preset `infer MODEL.onnx` falls back to when the model is deeper than
/// [`DEFAULT_PRESET`]'s levels (128-bit secure, see docs/bootstrapping.md).
pub const BOOTSTRAP_PRESET: &str = "BOOT_N16_L14";

/// The bundled default of `fhec infer` without a model: the small navigation policy (conv encoder,
/// actor head, Gym surrogate), its calibration frames and its 16 held-out test frames, embedded in the
/// binary so that it runs from a fresh clone anywhere.
pub const BUNDLED_MODEL_NAME: &str = "models/small/navigation.onnx";
static BUNDLED_MODEL: &[u8] = include_bytes!("../../../models/small/navigation.onnx");
static BUNDLED_CALIBRATION: &[u8] = include_bytes!("../../../models/small/calibration.npy");
static BUNDLED_FRAMES: &[u8] = include_bytes!("../../../models/small/test.npy");

/// What `fhec infer` runs.
#[derive(Clone, Copy, Debug)]
pub enum InferTarget<'a> {
    /// An ONNX model, compiled in process (calibration.npy next to it).
    Model(&'a Path),
    /// A plan from `fhec compile` (its recorded source model gives the reference).
    Plan(&'a Path),
    /// The bundled small navigation model.
    Bundled,
}

/// How `fhec infer` runs, besides the target.
#[derive(Clone, Debug)]
pub struct InferSettings<'a> {
    /// Frames (.npy); `None` for the bundled test frames.
    pub frames: Option<&'a Path>,
    /// Run only the first this many frames.
    pub max_frames: Option<usize>,
    pub json: bool,
    pub allow_insecure: bool,
    pub schedule: Schedule,
    /// Most bytes of live ciphertexts the parallel schedule may hold (`--live-memory-mib`).
    pub live_bytes_limit: Option<u64>,
    /// Most bytes of the plan's own rotation keys held at once (`--key-window-mib`).
    pub key_window_bytes: Option<u64>,
    /// Most bytes the scratch pool keeps between bootstraps (`--scratch-pool-mib`).
    pub scratch_pool_bytes: Option<u64>,
    /// Run every sparse-slot bootstrap with the full-slot circuit (the hidden
    /// `--full-slot-bootstraps`: the same plan and placement without the sparse circuits, for
    /// measuring what they change).
    pub full_slot_bootstraps: bool,
}

/// The default of `--key-window-mib` on `run` and `infer`. The window never holds less than the
/// running instruction's hoist group; at BOOT_N16_L14 the bundled models' largest needs 23 keys,
/// 698 / 690 MiB (small / full model) at once, so every budget up to 512 MiB gives that peak and
/// larger ones more (768: 758 / 768 MiB). 512 is the smallest peak for the fewest reads: 212 / 225
/// a frame (768: 202 / 218; 384: 218 / 230; `key_window` in bench/navigation/exec_bench on the
/// plans of `fhec compile`, session 7).
pub const DEFAULT_KEY_WINDOW_MIB: u64 = 512;

/// `--live-memory-mib` (or `--key-window-mib`) in bytes.
pub fn mib(v: Option<u64>) -> Option<u64> {
    v.map(|m| m.saturating_mul(1 << 20))
}

/// Which instructions run at once (`--schedule`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum ScheduleArg {
    /// One instruction after another; the CKKS kernels use both cores over RNS limbs.
    Sequential,
    /// Independent instructions (the ciphertexts of a tensor, the halves of a sum) at once.
    #[default]
    Parallel,
}

impl ScheduleArg {
    pub fn schedule(self) -> Schedule {
        match self {
            ScheduleArg::Sequential => Schedule::Sequential,
            ScheduleArg::Parallel => Schedule::parallel(),
        }
    }
}

/// Compiles a model with `fhec compile`'s defaults: [`DEFAULT_PRESET`], or [`BOOTSTRAP_PRESET`] when
/// the circuit is deeper than its levels. Returns the plan and the preset used.
fn compile_model(
    bytes: &[u8],
    graph: &Graph,
    calibration: &Tensor,
    shown: &str,
    source_model: Option<String>,
) -> Result<(Plan, &'static str), CliError> {
    let calibration: Vec<Vec<Tensor>> = fhec_ir::split_frames(graph, calibration)
        .map_err(|e| CliError::ir(&format!("{shown} calibration frames"), e))?
        .into_iter()
        .map(|t| vec![t])
        .collect();
    let model_name = Path::new(shown)
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    for preset in [DEFAULT_PRESET, BOOTSTRAP_PRESET] {
        let (params, bootstrap) = if preset == BOOTSTRAP_PRESET {
            let (literal, spec) = bootstrap_declaration(preset).map_err(exec_err)?;
            (literal, Some(spec))
        } else {
            let literal = CkksParamsLiteral::preset(preset)
                .map_err(|e| CliError::Usage(format!("preset {preset}: {e}")))?;
            (literal, None)
        };
        let options = CompileOptions {
            params_name: preset.into(),
            params,
            bootstrap,
            precision_bits: fhec_compiler::state::PRECISION_AUTO,
            conv: ConvStrategy::Auto,
            relu: ReluMethod::parse(DEFAULT_RELU).unwrap_or_default(),
            range_margin: 1.25,
            model_name: model_name.clone(),
            // The same options text as `fhec compile` with its defaults (and --bootstrap-preset for the
            // fallback), so both give the same fingerprint.
            fingerprint: fingerprint(
                bytes,
                &format!("{preset} auto auto {DEFAULT_RELU} None 1.25"),
            ),
            source_model: source_model.clone(),
        };
        match compile(graph.clone(), options, calibration.clone(), None, false) {
            Ok(out) => return Ok((out.plan, preset)),
            Err(e) if preset == DEFAULT_PRESET && is_depth_exhausted(&e) => continue,
            Err(e) => return Err(CliError::Usage(format!("{shown} (preset {preset}): {e}"))),
        }
    }
    Err(CliError::Usage(format!(
        "{shown}: no preset fits the circuit"
    )))
}

/// Whether compiling failed because the circuit is deeper than the parameters' levels (possibly inside
/// a pass).
fn is_depth_exhausted(e: &CompileError) -> bool {
    match e {
        CompileError::DepthExhausted { .. } => true,
        CompileError::InPass { source, .. } => is_depth_exhausted(source),
        _ => false,
    }
}

/// Compiles `model` (calibration.npy next to it).
fn compile_file(model: &Path) -> Result<(Plan, Graph), CliError> {
    let shown = model.display().to_string();
    let bytes = read_input(model, "model")?;
    let graph = fhec_onnx::import_file(model)?;
    let cal_path = model
        .parent()
        .unwrap_or(Path::new("."))
        .join("calibration.npy");
    let cal = fhec_ir::npy::read_npy(&cal_path).map_err(|e| {
        CliError::Usage(format!(
            "{shown}: compiling needs calibration frames at {}: {e} (or compile with `fhec compile` and pass the plan)",
            cal_path.display()
        ))
    })?;
    let (plan, _) = compile_model(&bytes, &graph, &cal, &shown, Some(shown.clone()))?;
    Ok((plan, graph))
}

/// The bundled model, compiled, and its reference graph.
fn compile_bundled() -> Result<(Plan, Graph), CliError> {
    let graph = fhec_onnx::import_bytes(BUNDLED_MODEL, BUNDLED_MODEL_NAME)?;
    let cal = fhec_ir::npy::parse_npy(BUNDLED_CALIBRATION, "bundled calibration.npy")
        .map_err(CliError::Npy)?;
    let (plan, _) = compile_model(BUNDLED_MODEL, &graph, &cal, BUNDLED_MODEL_NAME, None)?;
    Ok((plan, graph))
}

/// `fhec infer` without `--plaintext`.
pub fn run(target: InferTarget<'_>, settings: &InferSettings<'_>) -> Result<(), CliError> {
    let start = Instant::now();
    // The server side runs in this process: see `fhec run`.
    fhec_runtime::exec::memory::disable_transparent_huge_pages();
    let json = settings.json;
    let (plan, graph, shown) = match target {
        InferTarget::Model(model) => {
            let (plan, graph) = compile_file(model)?;
            (plan, graph, model.display().to_string())
        }
        InferTarget::Bundled => {
            let (plan, graph) = compile_bundled()?;
            (plan, graph, format!("{BUNDLED_MODEL_NAME} (bundled)"))
        }
        InferTarget::Plan(path) => {
            let plan = load_plan(path)?;
            let model = plan
                .source_model
                .clone()
                .map(PathBuf::from)
                .ok_or_else(|| {
                    CliError::Usage(format!(
                        "{}: the plan records no source model, which the reference outputs need",
                        path.display()
                    ))
                })?;
            let graph = fhec_onnx::import_file(&model)?;
            (plan, graph, path.display().to_string())
        }
    };
    let mut plan = plan;
    if settings.full_slot_bootstraps {
        for ins in &mut plan.instrs {
            if let fhec_ir::plan::CtOp::Bootstrap { x, slots: Some(_) } = ins.op {
                ins.op = fhec_ir::plan::CtOp::bootstrap(x);
            }
        }
    }
    let params = plan_params(&plan, settings.allow_insecure)?;
    let (batch, frames_file) = match settings.frames {
        Some(path) => (
            fhec_ir::npy::read_npy(path).map_err(CliError::Npy)?,
            path.display().to_string(),
        ),
        None => (
            fhec_ir::npy::parse_npy(BUNDLED_FRAMES, "bundled test.npy").map_err(CliError::Npy)?,
            "models/small/test.npy (bundled)".to_string(),
        ),
    };
    let mut frames =
        fhec_ir::split_frames(&graph, &batch).map_err(|e| CliError::ir(&frames_file, e))?;
    if let Some(n) = settings.max_frames {
        frames.truncate(n.max(1));
    }

    // Progress lines on stderr for the human report (bars only show on a terminal).
    let status = |line: String| {
        if !json {
            eprintln!("{line}");
        }
    };
    let plan_bootstraps = plan
        .instrs
        .iter()
        .filter(|i| matches!(i.op, fhec_ir::plan::CtOp::Bootstrap { .. }))
        .count();
    let sparse_bootstraps = plan
        .instrs
        .iter()
        .filter(|i| i.op.bootstrap_slots().is_some_and(|n| n < plan.slots))
        .count();
    status(format!(
        "{shown}: plan of {} instructions, N = 2^{}, {} bootstrap(s) per frame ({} sparse-slot; {:.1} s); {} frame(s) from {frames_file}",
        plan.instrs.len(),
        plan.params.log_n,
        plan_bootstraps,
        sparse_bootstraps,
        start.elapsed().as_secs_f64(),
        frames.len()
    ));

    // Client: keys. The evaluation keys go to a file as they are made, as `fhec keygen` writes them;
    // the server side opens that file and reads each key when it first needs it, as `fhec run` does.
    // The secret key stays here, with the decryptor.
    let keygen_start = Instant::now();
    let keys_report = KeysReport::new(
        &key_counts(&plan, &params).map_err(exec_err)?,
        &key_memory(&plan, &params).map_err(exec_err)?,
    );
    check_key_memory(&keys_report)?;
    status(format!("keygen: {keys_report} ..."));
    let scratch = ScratchDir::new()?;
    let eval_path = scratch.0.join("eval.keys");
    let pb = progress_bar(keys_report.total, "keygen", json);
    let (client, _, eval_size) = write_keys(&plan, &params, &eval_path, &pb)?;
    pb.finish_and_clear();
    let keygen_seconds = keygen_start.elapsed().as_secs_f64();
    status(format!(
        "keygen: done in {keygen_seconds:.1} s ({} of evaluation keys written to {})",
        human_bytes(eval_size),
        eval_path.display()
    ));
    let public = client.public;
    let decryptor = PlanDecryptor::new(&params, client.secret).map_err(exec_err)?;
    let open_start = Instant::now();
    let key_file = EvalKeyFile::open(&eval_path, &plan, &params).map_err(exec_err)?;
    let executor = PlanExecutor::from_key_file(&plan, &params, key_file).map_err(exec_err)?;
    status(format!(
        "server: keys opened and checked, resident keys read in {:.1} s",
        open_start.elapsed().as_secs_f64()
    ));

    let mut outputs = Vec::new();
    let mut reference = Vec::new();
    let mut block_err: Vec<(f64, usize)> = vec![(0.0, 0); plan.blocks.len()];
    let mut block_seconds = vec![0.0; plan.blocks.len()];
    let mut run_seconds = 0.0;
    let mut bootstraps = 0;
    let mut run_report = RunReport::default();
    let mut op_seconds = OpSecondsSum::default();
    for (k, frame) in frames.iter().enumerate() {
        let cts = encrypt_inputs(&plan, &params, &public, std::slice::from_ref(&frame.data))
            .map_err(exec_err)?;
        let pb = progress_bar(
            plan.instrs.len() as u64,
            &format!("frame {}/{}", k + 1, frames.len()),
            json,
        );
        let out = executor
            .run(
                cts,
                &ExecOptions {
                    keep_blocks: true,
                    progress: Some(pb.clone()),
                    schedule: settings.schedule,
                    live_bytes_limit: settings.live_bytes_limit,
                    key_window_bytes: settings.key_window_bytes,
                    scratch_pool_bytes: settings.scratch_pool_bytes,
                },
            )
            .map_err(exec_err)?;
        pb.finish_and_clear();
        status(format!(
            "frame {}/{}: {:.1} s on the server ({} bootstraps, peak {} live ciphertexts); {}",
            k + 1,
            frames.len(),
            out.stats.seconds,
            out.stats.bootstraps,
            out.stats.peak_live_ciphertexts,
            key_load_line(&out.stats)
        ));
        run_seconds += out.stats.seconds;
        op_seconds.add(&out.stats.op_seconds);
        bootstraps = out.stats.bootstraps;
        let st = &out.stats;
        run_report = RunReport {
            peak_live_bytes: st.peak_live_bytes,
            sequential_peak_live_bytes: st.sequential_peak_live_bytes,
            key_loads: st.key_loads,
            key_load_seconds: st.key_load_seconds,
            resident_key_bytes: st.resident_key_bytes,
            peak_window_keys: st.peak_window_keys,
            peak_window_key_bytes: st.peak_window_key_bytes,
            key_evictions: st.key_evictions,
            peak_cached_plaintexts: st.peak_cached_plaintexts,
            circuit_key_swaps: st.circuit_key_swaps,
            circuit_key_swap_seconds: st.circuit_key_swap_seconds,
            circuit_keys_kept: st.circuit_keys_kept,
            circuit_keys_read: st.circuit_keys_read,
            fused_sums: st.fused_sums,
            fused_products: st.fused_products,
            fused_fallbacks: st.fused_fallbacks,
            in_place_ops: st.in_place_ops,
            fused_mul_rescales: st.fused_mul_rescales,
            paired_bootstraps: st.paired_bootstraps,
            peak_rss_snapshot: st.peak_rss.clone().or(run_report.peak_rss_snapshot.take()),
            instructions: st.instructions,
            rotations: st.rotations,
            hoisted_rotations: st.hoisted_rotations,
            plaintexts_encoded: st.plaintexts_encoded,
            peak_live_ciphertexts: st.peak_live_ciphertexts,
            scale_alignments: st.scale_alignments,
            max_alignment_rel: st.max_alignment_rel,
        };
        let mut got = Vec::new();
        for (sig, cts) in plan.outputs.iter().zip(&out.outputs) {
            got.extend(decryptor.decrypt_tensor(sig, cts).map_err(exec_err)?);
        }
        outputs.push(got);
        let trace = fhec_ir::interpret_trace(&graph, std::slice::from_ref(frame))
            .map_err(|e| CliError::ir(&shown, e))?;
        let mut want = Vec::new();
        for o in graph.outputs() {
            want.extend(
                trace
                    .get(o.value)
                    .map(|t| t.data.clone())
                    .unwrap_or_default(),
            );
        }
        reference.push(want);
        for (b, (marker, cts)) in plan.blocks.iter().zip(&out.blocks).enumerate() {
            let got = decryptor
                .decrypt_tensor(&marker.tensor, cts)
                .map_err(exec_err)?;
            let node = graph
                .node_ids()
                .into_iter()
                .find(|id| graph.node(*id).is_ok_and(|n| n.name == marker.ir_node));
            if let Some(t) = node.and_then(|id| trace.node_output(id)) {
                for (a, g) in t.data.iter().zip(&got) {
                    block_err[b].0 += (a - g).abs();
                    block_err[b].1 += 1;
                }
            }
            block_seconds[b] += out.stats.block_seconds.get(b).copied().unwrap_or(0.0);
        }
    }
    let n_frames = frames.len().max(1) as f64;
    let max_abs_error = outputs
        .iter()
        .zip(&reference)
        .flat_map(|(o, r)| o.iter().zip(r).map(|(a, b)| (a - b).abs()))
        .fold(0.0, f64::max);
    let security = params.security();
    let report = InferReport {
        plan: shown.clone(),
        schedule: format!("{:?}", settings.schedule),
        keys: keys_report,
        frames: frames.len(),
        r2: crate::cmd_simulate::r2_score(&outputs, &reference),
        outputs,
        reference,
        max_abs_error,
        seconds: start.elapsed().as_secs_f64(),
        keygen_seconds,
        run_seconds_per_frame: run_seconds / n_frames,
        peak_rss_bytes: peak_rss_bytes(),
        op_seconds: op_seconds.mean(n_frames),
        blocks: plan
            .blocks
            .iter()
            .zip(block_err.iter().zip(&block_seconds))
            .map(|(m, ((sum, n), secs))| BlockReport {
                name: m.name.clone(),
                mae: sum / (*n).max(1) as f64,
                seconds: secs / n_frames,
            })
            .collect(),
        params: ParamsReport {
            log_n: plan.params.log_n,
            log_qp: params.log_qp(),
            security_bits: security.secure_128.then_some(128),
            levels: plan.params.max_level(),
            log_scale: plan.params.log_default_scale,
            bootstraps,
            sparse_bootstraps,
        },
        run: run_report,
    };
    let text = if json {
        serde_json::to_string_pretty(&report)
            .map_err(|e| CliError::Usage(format!("serialising the report: {e}")))?
            + "\n"
    } else {
        human_report(&report)
    };
    use std::io::Write;
    std::io::stdout().lock().write_all(text.as_bytes())?;
    Ok(())
}

fn human_bytes(b: u64) -> String {
    format!("{:.2} GiB", b as f64 / GIB)
}

fn human_report(r: &InferReport) -> String {
    let mut s = format!(
        "encrypted inference of {} on {} frame(s): N = 2^{}, log2(QP) = {:.1}, {} levels, {}, {} bootstrap(s) per frame\n",
        r.plan,
        r.frames,
        r.params.log_n,
        r.params.log_qp,
        r.params.levels,
        match r.params.security_bits {
            Some(b) => format!("{b}-bit secure"),
            None => "INSECURE test parameters".into(),
        },
        r.params.bootstraps
    );
    s.push_str(&format!("{}; schedule {}\n", r.keys, r.schedule));
    s.push_str(&format!(
        "{:<20} {:>12} {:>10}\n",
        "block", "MAE", "seconds"
    ));
    for b in &r.blocks {
        s.push_str(&format!(
            "{:<20} {:>12.3e} {:>10.3}\n",
            b.name, b.mae, b.seconds
        ));
    }
    for (k, (o, want)) in r.outputs.iter().zip(&r.reference).enumerate().take(8) {
        let f = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:.6}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        s.push_str(&format!(
            "frame {k}: decrypted [{}] reference [{}]\n",
            f(o),
            f(want)
        ));
    }
    s.push_str(&op_seconds_line(&r.op_seconds));
    s.push('\n');
    s.push_str(&format!(
        "max abs error {:.3e}, R^2 {}, keygen {:.2} s, run {:.2} s/frame, total {:.2} s, peak RSS {}\n",
        r.max_abs_error,
        r.r2.map_or("n/a (one frame)".into(), |v| format!("{v:.6}")),
        r.keygen_seconds,
        r.run_seconds_per_frame,
        r.seconds,
        r.peak_rss_bytes
            .map_or("n/a".into(), |b| format!("{:.1} MiB", b as f64 / 1048576.0))
    ));
    s
}
