//! What the passes read and write: the tensor graph, the options, calibration facts, the plan.

use std::collections::BTreeMap;

use fhec_ir::ckks_params::CkksParamsLiteral;
use fhec_ir::plan::{BootstrapSpec, Plan};
use fhec_ir::{Graph, NodeId, Tensor, ValueId};

/// How convolutions are lowered.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvStrategy {
    /// Homomorphic DFT of row-packed input (the paper's method).
    Hft,
    /// Diagonal / BSGS matrix-vector product on the packed (flattened) layout.
    Packed,
    /// Per layer, whichever the cost model predicts is faster.
    Auto,
}

impl ConvStrategy {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "hft" => Some(Self::Hft),
            "packed" => Some(Self::Packed),
            "auto" => Some(Self::Auto),
            _ => None,
        }
    }
}

/// How ReLU is approximated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReluMethod {
    /// Cheon-Kim-Kim CompG compositions (the paper's choice).
    CompG,
    /// Lee-Lee-Kim-No composite minimax sign: about a third less depth for the same precision.
    Minimax,
}

/// CompG, as issue #6 asks: measured on the small navigation model (BOOT_N16_L10, 10 bits) it is
/// deeper (137 vs 101 levels) but needs fewer bootstraps (27 vs 32), is predicted faster (1182 s vs
/// 1377 s) and simulates closer to the reference (action error 8.1e-4 vs 1.3e-3); docs/compiler.md.
impl Default for ReluMethod {
    fn default() -> Self {
        Self::CompG
    }
}

impl ReluMethod {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "compg" => Some(Self::CompG),
            "minimax" => Some(Self::Minimax),
            _ => None,
        }
    }
}

/// Options of one compilation.
#[derive(Clone, Debug, PartialEq)]
pub struct CompileOptions {
    /// Name of the CKKS preset (for the report).
    pub params_name: String,
    pub params: CkksParamsLiteral,
    /// Bootstrapping, if the chosen parameters provide it; without it a too-deep circuit is refused.
    pub bootstrap: Option<BootstrapSpec>,
    /// One precision for every approximation, in bits (CompG alpha; Tanh fit target 2^-bits), or
    /// [`PRECISION_AUTO`] (the default): per-activation absolute error targets
    /// (`lower::activation::ErrorBudget`).
    pub precision_bits: u32,
    pub conv: ConvStrategy,
    pub relu: ReluMethod,
    /// Calibrated ranges are widened by this factor before fitting approximations.
    pub range_margin: f64,
    pub model_name: String,
    /// Digest of the model bytes and the options.
    pub fingerprint: String,
    /// Path of the model file, recorded in the plan.
    pub source_model: Option<String>,
}

/// `CompileOptions::precision_bits` that selects the per-activation error budget instead of one
/// precision for all (`fhec compile` without `--precision`).
pub const PRECISION_AUTO: u32 = 0;

impl CompileOptions {
    /// The `--precision` override, if one was given.
    pub fn explicit_precision(&self) -> Option<u32> {
        (self.precision_bits != PRECISION_AUTO).then_some(self.precision_bits)
    }
}

/// Observed range of one IR value over the calibration frames.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Range {
    pub min: f64,
    pub max: f64,
}

impl Range {
    pub fn max_abs(&self) -> f64 {
        self.min.abs().max(self.max.abs())
    }
}

/// The lowering picked for one convolution and the predicted cost of both candidates (seconds).
#[derive(Clone, Debug, PartialEq)]
pub struct ConvChoice {
    pub node: String,
    pub chosen: ConvStrategy,
    pub hft_seconds: Option<f64>,
    pub packed_seconds: Option<f64>,
    pub note: String,
}

/// How one non-polynomial op was approximated (for the report).
#[derive(Clone, Debug, PartialEq)]
pub struct ApproxChoice {
    pub node: String,
    pub what: String,
    /// Interval the approximation is valid on.
    pub domain: (f64, f64),
    /// Multiplicative depth it uses.
    pub depth: u32,
    /// Bound of its absolute error on the domain.
    pub error_bound: f64,
}

/// The compilation state passed from pass to pass.
#[derive(Clone, Debug)]
pub struct CompileState {
    pub graph: Graph,
    pub options: CompileOptions,
    /// Calibration frames: one tensor per graph input, per frame.
    pub calibration: Vec<Vec<Tensor>>,
    /// Per-value ranges (set by `calibrate`).
    pub ranges: Option<BTreeMap<ValueId, Range>>,
    /// Per-convolution lowering choice (set by `select-conv`).
    pub conv_choices: BTreeMap<NodeId, ConvChoice>,
    /// Approximations chosen by `lower`.
    pub approximations: Vec<ApproxChoice>,
    /// The plan; set by `lower`, unmanaged (no levels, scales, rescales) until `manage-scales` ran.
    pub plan: Option<Plan>,
    pub managed: bool,
    /// Levels the circuit needs (set by `manage-scales`).
    pub depth_needed: Option<u32>,
    /// For each tensor-level input value of the unmanaged plan: the depth its consumer's lowering
    /// needs (set by `lower`); bootstrap placement refreshes such a value before that consumer when
    /// fewer levels are left, instead of refreshing values in the middle of an approximation.
    pub level_hints: BTreeMap<fhec_ir::plan::CtId, u32>,
    /// ReLUs lowered with both a fused and an unfused last stage (set by `lower`); `manage-scales`
    /// keeps, per ciphertext, the one that leaves more levels where it runs.
    pub relu_variants: Vec<ReluVariant>,
    /// What the bootstrap placement search found (set by `manage-scales` when bootstrapping is
    /// declared).
    pub placement: Option<PlacementSummary>,
    /// How the bootstrap inputs were scaled into the declared range (set by `manage-scales`).
    pub bootstrap_inputs: Option<crate::passes::bootstrap_inputs::BootstrapInputs>,
}

/// A ReLU ciphertext whose last stage was emitted twice (unmanaged ids): fused with the product by
/// `(M/2) u` (`fhec_approx::CompgRelu::plan_pair`) in `fused` and unfused in `unfused` (half-open id
/// ranges, each after the shared stages). Users read `fused_out`; when the unfused twin is kept,
/// `fused_out` stands for `unfused_out`.
#[derive(Clone, Debug, PartialEq)]
pub struct ReluVariant {
    /// The ReLU's input ciphertext (the factors of the fused stage are products of it by constants).
    pub input: fhec_ir::plan::CtId,
    /// The last stage's input.
    pub last_stage_input: fhec_ir::plan::CtId,
    /// Levels of the last stage in both (the unfused one then takes one more for the product).
    pub last_stage_depth: u32,
    pub fused: (u32, u32),
    pub fused_out: fhec_ir::plan::CtId,
    pub unfused: (u32, u32),
    pub unfused_out: fhec_ir::plan::CtId,
}

/// The bootstrap placement search's result against the greedy placement it starts from.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PlacementSummary {
    /// Predicted seconds and bootstraps of the greedy placement (refresh as late as possible).
    pub greedy_seconds: f64,
    pub greedy_bootstraps: usize,
    /// The same for the placement kept.
    pub seconds: f64,
    pub bootstraps: usize,
    /// Hint groups where the kept placement forces a refresh, of all groups.
    pub forced_groups: usize,
    pub groups: usize,
    /// Placements scheduled and priced.
    pub tried: usize,
    /// The highest level the inputs could be encrypted at, and the level kept (lower when the
    /// levels above it were only carried to the first refresh; session 9).
    pub top_input_level: u32,
    pub input_level: u32,
}

impl CompileState {
    pub fn new(graph: Graph, options: CompileOptions, calibration: Vec<Vec<Tensor>>) -> Self {
        Self {
            graph,
            options,
            calibration,
            ranges: None,
            conv_choices: BTreeMap::new(),
            approximations: Vec::new(),
            plan: None,
            managed: false,
            depth_needed: None,
            level_hints: BTreeMap::new(),
            relu_variants: Vec::new(),
            placement: None,
            bootstrap_inputs: None,
        }
    }
}
