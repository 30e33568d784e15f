//! `fhec simulate PLAN --input FRAMES.npy`: runs the plan on cleartext slot vectors (no cryptography,
//! same op semantics) and compares with the reference interpreter on the source model.

use std::path::PathBuf;

use serde::Serialize;

use crate::cmd_compile::{import_model, read_frames, read_plan, CompileCmdError};
use fhec_ir::plan::simulate;

#[derive(clap::Args, Debug, Clone)]
pub struct SimulateArgs {
    /// The plan written by `fhec compile`.
    pub plan: PathBuf,
    /// Frames (.npy, [batch, ...input shape]).
    #[arg(long)]
    pub input: PathBuf,
    /// The model for the reference outputs. Default: the model path recorded in the plan.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct BlockJson {
    name: String,
    mae: f64,
    max_abs_error: f64,
}

#[derive(Debug, Serialize)]
struct DomainJson {
    frame: usize,
    what: String,
    lo: f64,
    hi: f64,
    min: f64,
    max: f64,
}

#[derive(Debug, Serialize)]
struct SimulateJson {
    /// Per frame, every output's values flattened in output order.
    outputs: Vec<Vec<f64>>,
    reference: Vec<Vec<f64>>,
    max_abs_error: f64,
    /// Coefficient of determination over frames, averaged over output elements (null for one frame).
    r2: Option<f64>,
    blocks: Vec<BlockJson>,
    domain_violations: Vec<DomainJson>,
    bootstraps_simulated: usize,
    frames: usize,
}

/// R^2 per output element across frames, averaged over the elements whose reference varies (None for
/// fewer than two frames). `fhec infer` reports the same figure for encrypted runs.
pub fn r2_score(outputs: &[Vec<f64>], reference: &[Vec<f64>]) -> Option<f64> {
    let n = reference.len();
    if n < 2 {
        return None;
    }
    let dims = reference[0].len();
    let mut scores = Vec::new();
    for d in 0..dims {
        let mean = reference.iter().map(|r| r[d]).sum::<f64>() / n as f64;
        let ss_tot: f64 = reference.iter().map(|r| (r[d] - mean).powi(2)).sum();
        let ss_res: f64 = reference
            .iter()
            .zip(outputs)
            .map(|(r, o)| (r[d] - o[d]).powi(2))
            .sum();
        if ss_tot > 0.0 {
            scores.push(1.0 - ss_res / ss_tot);
        }
    }
    (!scores.is_empty()).then(|| scores.iter().sum::<f64>() / scores.len() as f64)
}

pub fn run(args: &SimulateArgs) -> Result<(), CompileCmdError> {
    let plan = read_plan(&args.plan)?;
    fhec_ir::plan::verify(&plan)?;
    let model = match (&args.model, &plan.source_model) {
        (Some(m), _) => m.clone(),
        (None, Some(m)) => PathBuf::from(m),
        (None, None) => {
            return Err(CompileCmdError::Option {
                option: "model",
                value: String::new(),
                message: "the plan records no model; pass --model".into(),
            })
        }
    };
    let graph = import_model(&model)?;
    let frames = read_frames(&graph, &args.input)?;
    let mut outputs = Vec::new();
    let mut reference = Vec::new();
    let mut block_sum: Vec<(f64, f64, usize)> = vec![(0.0, 0.0, 0); plan.blocks.len()];
    let mut violations = Vec::new();
    let mut bootstraps = 0;
    for (k, frame) in frames.iter().enumerate() {
        let trace = fhec_ir::interpret_trace(&graph, frame)?;
        let sim = simulate(
            &plan,
            &frame.iter().map(|t| t.data.clone()).collect::<Vec<_>>(),
        )?;
        bootstraps += sim.bootstraps;
        let mut refs = Vec::new();
        for o in graph.outputs() {
            refs.extend(
                trace
                    .get(o.value)
                    .map(|t| t.data.clone())
                    .unwrap_or_default(),
            );
        }
        reference.push(refs);
        outputs.push(sim.outputs.concat());
        for (b, (m, (_, got))) in plan.blocks.iter().zip(&sim.blocks).enumerate() {
            let node = graph.node_ids().into_iter().find(|id| {
                graph
                    .node(*id)
                    .map(|n| n.name == m.ir_node)
                    .unwrap_or(false)
            });
            if let Some(t) = node.and_then(|id| trace.node_output(id)) {
                for (a, g) in t.data.iter().zip(got) {
                    let e = (a - g).abs();
                    block_sum[b].0 += e;
                    block_sum[b].1 = block_sum[b].1.max(e);
                    block_sum[b].2 += 1;
                }
            }
        }
        for v in sim.domain_violations {
            violations.push(DomainJson {
                frame: k,
                what: v.what,
                lo: v.lo,
                hi: v.hi,
                min: v.min,
                max: v.max,
            });
        }
    }
    let max_abs_error = outputs
        .iter()
        .zip(&reference)
        .flat_map(|(o, r)| o.iter().zip(r).map(|(a, b)| (a - b).abs()))
        .fold(0.0, f64::max);
    let r2 = r2_score(&outputs, &reference);
    let blocks = plan
        .blocks
        .iter()
        .zip(&block_sum)
        .map(|(m, (sum, max, n))| BlockJson {
            name: m.name.clone(),
            mae: sum / (*n).max(1) as f64,
            max_abs_error: *max,
        })
        .collect();
    let report = SimulateJson {
        outputs,
        reference,
        max_abs_error,
        r2,
        blocks,
        domain_violations: violations,
        bootstraps_simulated: bootstraps,
        frames: frames.len(),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "simulated {} frames of {} (no encryption)",
            report.frames,
            args.plan.display()
        );
        for b in &report.blocks {
            println!(
                "  {:<16} mae {:.3e}  max {:.3e}",
                b.name, b.mae, b.max_abs_error
            );
        }
        println!(
            "output max abs error {:.3e}, R^2 {}",
            report.max_abs_error,
            r2.map_or("n/a (one frame)".to_string(), |v| format!("{v:.6}"))
        );
        if report.bootstraps_simulated > 0 {
            println!(
                "{} bootstraps simulated with EvalMod's systematic error (its noise is not simulated)",
                report.bootstraps_simulated
            );
        }
        for v in &report.domain_violations {
            println!("warning: frame {}: {} went to [{:.4}, {:.4}], outside the calibrated domain [{:.4}, {:.4}]", v.frame, v.what, v.min, v.max, v.lo, v.hi);
        }
    }
    Ok(())
}
