//! The compile report: depth, levels, bootstraps, keys, operation counts, predicted error per block
//! and predicted time and memory.

use rayon::prelude::*;
use serde::Serialize;

use fhec_ir::interp::{interpret_traces, Trace};
use fhec_ir::plan::{simulate, Plan};
use fhec_ir::{NodeId, Tensor, ValueId};

use crate::cost::{constant_bytes, plan_cost, plan_cost_with, BootstrapKeys, PlanCost};
use crate::error::CompileError;
use crate::state::{CompileState, ConvStrategy};

/// Predicted error of one block.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BlockError {
    pub name: String,
    pub ir_node: String,
    /// Max |plan - reference| over the calibration frames simulated, plus the CKKS noise estimate.
    pub predicted_max_abs_error: f64,
    pub predicted_mae: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ConvReport {
    pub node: String,
    pub lowering: String,
    pub hft_seconds: Option<f64>,
    pub packed_seconds: Option<f64>,
    pub note: String,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ApproxReport {
    pub node: String,
    pub what: String,
    pub domain: (f64, f64),
    pub depth: u32,
    pub error_bound: f64,
}

/// Everything `fhec compile` prints.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CompileReport {
    pub model: String,
    pub fingerprint: String,
    pub params: String,
    pub log_n: u32,
    pub log_qp: u32,
    pub slots: usize,
    pub depth_needed: u32,
    pub levels_available: u32,
    pub input_level: u32,
    pub bootstrapping_declared: bool,
    pub bootstraps: usize,
    pub rotations: usize,
    /// Rotation keys, the plan's and (when counted) the bootstrapping circuit's.
    pub rotation_keys: usize,
    /// Every key key generation makes, the public key included (`cost::KeyMemory::total`).
    pub keys: usize,
    /// Bytes of the switching keys, each cut to the level of its last use as the runtime cuts
    /// them, the bootstrapping keys included when counted.
    pub key_bytes: u64,
    /// The rotation keys only the bootstrapping circuit needs; None when the plan bootstraps but
    /// the circuit's rotations were not supplied ([`CompileReport::count_bootstrap_keys`]), so that
    /// `keys`, `key_bytes` and the peak memory leave them out.
    pub bootstrap_rotation_keys: Option<usize>,
    pub ct_ct_mults: usize,
    pub ct_pt_mults: usize,
    pub rescales: usize,
    pub instructions: usize,
    pub constants: usize,
    pub constant_values: usize,
    /// Bytes of the constants' values in the binary plan's data section (`cost::constant_bytes`); the
    /// rest of the plan (header JSON) is small next to it.
    pub plan_bytes: u64,
    pub predicted_seconds: f64,
    pub predicted_peak_bytes: u64,
    pub predicted_output_max_abs_error: f64,
    pub blocks: Vec<BlockError>,
    pub convolutions: Vec<ConvReport>,
    pub approximations: Vec<ApproxReport>,
    pub frames_used_for_prediction: usize,
    /// The bootstrap placement search against the greedy placement (when bootstrapping is declared).
    pub placement: Option<crate::state::PlacementSummary>,
    /// The bootstrap inputs' scaling into the declared range (when bootstrapping is declared).
    pub bootstrap_inputs: Option<crate::passes::bootstrap_inputs::BootstrapInputs>,
    /// The sparse-slot bootstraps by slot count, ascending (the rest run over all slots).
    pub sparse_bootstraps: Vec<SparseBootstraps>,
    /// Predicted seconds the sparse-slot bootstraps save against full ones (already taken off
    /// `predicted_seconds`).
    pub sparse_seconds_saved: f64,
    /// The most key bytes a server reading its keys from the key file holds at once (resident keys
    /// plus the widest window of the plan's own rotation keys), when the runtime supplied it
    /// ([`CompileReport::count_server_keys`]); `predicted_peak_bytes` then counts this instead of
    /// every key at once.
    pub server_key_bytes: Option<u64>,
}

/// How many bootstraps refresh values over `slots` slots (a sparse-slot circuit).
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct SparseBootstraps {
    pub slots: usize,
    pub count: usize,
}

/// The plan's sparse-slot bootstraps by slot count.
fn sparse_bootstraps(plan: &Plan) -> Vec<SparseBootstraps> {
    let mut by_slots: std::collections::BTreeMap<usize, usize> = Default::default();
    for n in plan.instrs.iter().filter_map(|i| i.op.bootstrap_slots()) {
        *by_slots.entry(n).or_insert(0) += 1;
    }
    by_slots
        .into_iter()
        .map(|(slots, count)| SparseBootstraps { slots, count })
        .collect()
}

/// CKKS noise estimate added to the approximation error: a few times the fresh-encryption noise
/// (about 6 sigma sqrt(N) / scale) per level consumed.
fn ckks_noise(plan: &Plan, depth: u32) -> f64 {
    let p = &plan.params;
    let fresh = 6.0 * p.error_std_dev * f64::from(1u32 << p.log_n.min(30)).sqrt()
        / 2f64.powi(p.log_default_scale as i32);
    fresh * f64::from(depth + 1) * 4.0
}

/// Simulates `plan` on `frames` and compares outputs and blocks with the reference interpreter:
/// returns (per-block (max abs, mean abs)), output max abs error.
pub fn predict_errors(
    state: &CompileState,
    plan: &Plan,
    frames: &[Vec<Tensor>],
) -> Result<(Vec<(f64, f64)>, f64), CompileError> {
    let g = &state.graph;
    let by_name = |name: &str| -> Option<NodeId> {
        g.node_ids()
            .into_iter()
            .find(|id| g.node(*id).map(|n| n.name == name).unwrap_or(false))
    };
    // The reference traces: chunks of frames interpreted in lockstep (a Dense layer's weights are
    // then read once per chunk), chunks on the threads.
    let traces: Vec<Trace> = frames
        .par_chunks(REFERENCE_CHUNK)
        .map(|chunk| interpret_traces(g, chunk))
        .collect::<Result<Vec<_>, _>>()?
        .into_iter()
        .flatten()
        .collect();
    // Per frame: (per-block (max, mean) error, output max error); frames run in parallel.
    let per_frame = frames
        .par_iter()
        .zip(&traces)
        .map(
            |(frame, trace)| -> Result<(Vec<(f64, f64)>, f64), CompileError> {
                let inputs: Vec<Vec<f64>> = frame.iter().map(|t| t.data.clone()).collect();
                let sim = simulate(plan, &inputs)?;
                let mut blocks = vec![(0.0f64, 0.0f64); plan.blocks.len()];
                for (k, (m, (_, got))) in plan.blocks.iter().zip(&sim.blocks).enumerate() {
                    if let Some(t) = by_name(&m.ir_node).and_then(|id| trace.get(ValueId::of(id))) {
                        let errs: Vec<f64> =
                            t.data.iter().zip(got).map(|(a, b)| (a - b).abs()).collect();
                        let max = errs.iter().copied().fold(0.0, f64::max);
                        let mean = errs.iter().sum::<f64>() / errs.len().max(1) as f64;
                        blocks[k] = (max, mean);
                    }
                }
                let mut out_err = 0.0f64;
                for (o, got) in g.outputs().iter().zip(&sim.outputs) {
                    if let Some(t) = trace.get(o.value) {
                        for (a, b) in t.data.iter().zip(got) {
                            out_err = out_err.max((a - b).abs());
                        }
                    }
                }
                Ok((blocks, out_err))
            },
        )
        .collect::<Result<Vec<_>, CompileError>>()?;
    let count = per_frame.len();
    let mut blocks = vec![(0.0f64, 0.0f64); plan.blocks.len()];
    let mut out_err = 0.0f64;
    for (frame_blocks, frame_err) in per_frame {
        for (b, f) in blocks.iter_mut().zip(frame_blocks) {
            b.0 = b.0.max(f.0);
            b.1 += f.1;
        }
        out_err = out_err.max(frame_err);
    }
    for b in &mut blocks {
        b.1 /= count.max(1) as f64;
    }
    Ok((blocks, out_err))
}

/// Frames of the error prediction interpreted together (see `predict_errors`).
const REFERENCE_CHUNK: usize = 8;

/// Frames used to predict the error (the first ones of the calibration set).
pub const PREDICTION_FRAMES: usize = 16;

/// Slot operations the error prediction may spend (a few seconds).
pub const PREDICTION_WORK: f64 = 4e9;

pub fn build_report(state: &CompileState, plan: &Plan) -> Result<CompileReport, CompileError> {
    let cost = plan_cost(plan);
    let summary = fhec_ir::plan::verify(plan)?;
    // Simulation costs instructions x slots per frame: large plans predict from fewer frames.
    let work = (plan.instrs.len() * plan.slots).max(1) as f64;
    let count = ((PREDICTION_WORK / work) as usize).clamp(1, PREDICTION_FRAMES);
    let frames: Vec<Vec<Tensor>> = state.calibration.iter().take(count).cloned().collect();
    let (block_errs, out_err) = predict_errors(state, plan, &frames)?;
    let noise = ckks_noise(plan, summary.depth_used);
    let blocks = plan
        .blocks
        .iter()
        .zip(&block_errs)
        .map(|(m, (max, mae))| BlockError {
            name: m.name.clone(),
            ir_node: m.ir_node.clone(),
            predicted_max_abs_error: max + noise,
            predicted_mae: mae + noise,
        })
        .collect();
    let convolutions = state
        .conv_choices
        .values()
        .map(|c| ConvReport {
            node: c.node.clone(),
            lowering: match c.chosen {
                ConvStrategy::Hft => "hft",
                ConvStrategy::Packed => "packed",
                ConvStrategy::Auto => "auto",
            }
            .into(),
            hft_seconds: c.hft_seconds,
            packed_seconds: c.packed_seconds,
            note: c.note.clone(),
        })
        .collect();
    let approximations = state
        .approximations
        .iter()
        .map(|a| ApproxReport {
            node: a.node.clone(),
            what: a.what.clone(),
            domain: a.domain,
            depth: a.depth,
            error_bound: a.error_bound,
        })
        .collect();
    let input_level = plan
        .inputs
        .first()
        .and_then(|s| s.cts.first())
        .map_or(0, |c| c.level);
    let sparse = sparse_bootstraps(plan);
    // `plan_cost` prices every bootstrap at the full circuit; the sparse ones cost less.
    let sparse_seconds_saved = crate::bootstrap_cost::sparse_savings(
        &crate::cost::CostTable::new(&plan.params),
        sparse
            .iter()
            .flat_map(|b| std::iter::repeat_n(b.slots, b.count)),
    );
    Ok(CompileReport {
        model: plan.model_name.clone(),
        fingerprint: plan.model_fingerprint.clone(),
        params: state.options.params_name.clone(),
        log_n: plan.params.log_n,
        log_qp: plan.params.log_q.iter().chain(&plan.params.log_p).sum(),
        slots: plan.slots,
        depth_needed: state.depth_needed.unwrap_or(summary.depth_used),
        levels_available: plan.max_level(),
        input_level,
        bootstrapping_declared: plan.bootstrap.is_some(),
        bootstraps: cost.bootstraps,
        rotations: cost.rotations,
        rotation_keys: cost.keys.rotations,
        keys: cost.keys.total(),
        key_bytes: cost.keys.bytes,
        bootstrap_rotation_keys: bootstrap_rotation_keys(&cost),
        ct_ct_mults: cost.ct_ct_mults,
        ct_pt_mults: cost.ct_pt_mults,
        rescales: cost.rescales,
        instructions: plan.instrs.len(),
        constants: plan.constants.len(),
        constant_values: plan.constants.iter().map(|c| c.data.len()).sum(),
        plan_bytes: constant_bytes(&plan.constants),
        predicted_seconds: cost.seconds - sparse_seconds_saved,
        predicted_peak_bytes: cost.peak_bytes,
        predicted_output_max_abs_error: out_err + noise,
        blocks,
        convolutions,
        approximations,
        frames_used_for_prediction: frames.len(),
        placement: state.placement.clone(),
        bootstrap_inputs: state.bootstrap_inputs.clone(),
        sparse_bootstraps: sparse,
        sparse_seconds_saved,
        server_key_bytes: None,
    })
}

/// The report's count of the circuit's rotation keys (None when they were not counted).
fn bootstrap_rotation_keys(cost: &PlanCost) -> Option<usize> {
    cost.keys
        .bootstrap_rotations_counted
        .then_some(cost.keys.bootstrap_rotations)
}

impl CompileReport {
    /// Counts the bootstrapping circuit's keys (its rotations, from the runtime that builds the
    /// circuit) into `keys`, `rotation_keys`, `key_bytes` and the predicted peak memory of this
    /// report of `plan`.
    pub fn count_bootstrap_keys(&mut self, plan: &Plan, keys: &BootstrapKeys) {
        let with = plan_cost_with(plan, Some(keys));
        let without = plan_cost(plan);
        self.rotation_keys = with.keys.rotations;
        self.keys = with.keys.total();
        // A peak that already counts the server's keys (`count_server_keys`) stays as it is.
        if self.server_key_bytes.is_none() {
            self.predicted_peak_bytes =
                self.predicted_peak_bytes.saturating_sub(without.keys.bytes) + with.keys.bytes;
        }
        self.key_bytes = with.keys.bytes;
        self.bootstrap_rotation_keys = bootstrap_rotation_keys(&with);
    }

    /// Counts the keys in the predicted peak memory as a server on a key file holds them: at most
    /// `held_at_once` bytes (from the runtime's key liveness, which knows the bootstrapping circuits'
    /// phases; `fhec_runtime::exec::key_memory`), instead of all `key_bytes` at once.
    pub fn count_server_keys(&mut self, held_at_once: u64) {
        let counted = self.server_key_bytes.unwrap_or(self.key_bytes);
        self.predicted_peak_bytes =
            self.predicted_peak_bytes.saturating_sub(counted) + held_at_once;
        self.server_key_bytes = Some(held_at_once);
    }

    /// Human-readable form.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let mb = |b: u64| b as f64 / (1024.0 * 1024.0);
        s += &format!("model {} (fingerprint {})\n", self.model, self.fingerprint);
        s += &format!(
            "params {}: N = 2^{}, log2(QP) = {}, {} slots\n",
            self.params, self.log_n, self.log_qp, self.slots
        );
        s += &format!(
            "depth {} of {} levels (inputs encrypted at level {}); bootstraps {}{}\n",
            self.depth_needed,
            self.levels_available,
            self.input_level,
            self.bootstraps,
            if self.bootstrapping_declared {
                " (bootstrapping declared by the parameters; simulated with EvalMod's systematic error)"
            } else {
                ""
            }
        );
        s += &format!(
            "ops: {} instructions, {} rotations, {} ct-ct mults, {} ct-pt mults, {} rescales\n",
            self.instructions, self.rotations, self.ct_ct_mults, self.ct_pt_mults, self.rescales
        );
        s += &format!(
            "keys: {} ({} rotation keys{}), {:.1} MiB, each cut to the level of its last use{}\n",
            self.keys,
            self.rotation_keys,
            match self.bootstrap_rotation_keys {
                Some(k) if k > 0 => format!(", {k} of them for bootstrapping"),
                _ => String::new(),
            },
            mb(self.key_bytes),
            if self.bootstrap_rotation_keys.is_none() {
                "; without the bootstrapping circuit's rotation keys (only the runtime knows them)"
            } else {
                ""
            }
        );
        s += &format!(
            "constants: {} vectors, {} values, {:.1} MiB in the plan\n",
            self.constants,
            self.constant_values,
            mb(self.plan_bytes)
        );
        s += &format!(
            "predicted: {:.2} s (fhec infer, 2 threads), peak memory {:.1} MiB{}\n",
            self.predicted_seconds,
            mb(self.predicted_peak_bytes),
            self.server_key_bytes.map_or_else(String::new, |b| format!(
                " (keys: at most {:.1} MiB held at once by a server on its key file)",
                mb(b)
            ))
        );
        if let Some(p) = &self.placement {
            s += &format!(
                "bootstrap placement: {} bootstraps, {:.2} s predicted (greedy: {}, {:.2} s); refreshes forced at {} of {} boundaries, {} placements tried{}\n",
                p.bootstraps,
                p.seconds,
                p.greedy_bootstraps,
                p.greedy_seconds,
                p.forced_groups,
                p.groups,
                p.tried,
                if p.input_level < p.top_input_level {
                    format!(
                        "; inputs encrypted at level {} rather than {} (the levels between were only carried to the first refresh)",
                        p.input_level, p.top_input_level
                    )
                } else {
                    String::new()
                }
            );
        }
        if self.bootstrapping_declared && self.bootstraps > 0 {
            let sparse: usize = self.sparse_bootstraps.iter().map(|b| b.count).sum();
            let by_slots: Vec<String> = self
                .sparse_bootstraps
                .iter()
                .rev()
                .map(|b| format!("{} x {} slots", b.count, b.slots))
                .collect();
            s += &format!(
                "sparse-slot bootstraps: {sparse} of {}{}\n",
                self.bootstraps,
                if sparse > 0 {
                    format!(
                        " ({}; {:.2} s predicted below full-slot ones)",
                        by_slots.join(", "),
                        self.sparse_seconds_saved
                    )
                } else {
                    String::new()
                }
            );
        }
        if let Some(b) = &self.bootstrap_inputs {
            s += &format!(
                "bootstrap inputs: bound {:.3}, EvalMod error at the waterline <= {:.2e} (simulated, margin included); {} of {} labelled lower (factor <= {:.2}; {} folded into their products, {} by a product and rescale, {} at level 0 left); predicted refresh error <= {:.2e}\n",
                b.max_bound,
                b.max_evalmod_error,
                b.folded + b.inserted,
                b.bootstraps,
                b.max_factor,
                b.folded,
                b.inserted,
                b.unscaled,
                b.max_predicted_error
            );
        }
        for c in &self.convolutions {
            let f = |x: Option<f64>| x.map_or("n/a".to_string(), |v| format!("{v:.2} s"));
            s += &format!(
                "conv {}: {} (hft {}, packed {}) {}\n",
                c.node,
                c.lowering,
                f(c.hft_seconds),
                f(c.packed_seconds),
                c.note
            );
        }
        for a in &self.approximations {
            s += &format!(
                "approx {}: {}, depth {}, error bound {:.3e}\n",
                a.node, a.what, a.depth, a.error_bound
            );
        }
        s += &format!(
            "predicted error over {} calibration frames:\n",
            self.frames_used_for_prediction
        );
        for b in &self.blocks {
            s += &format!(
                "  {:<16} max {:.3e}  mae {:.3e}  ({})\n",
                b.name, b.predicted_max_abs_error, b.predicted_mae, b.ir_node
            );
        }
        s += &format!(
            "  output max abs error {:.3e}\n",
            self.predicted_output_max_abs_error
        );
        s
    }
}
