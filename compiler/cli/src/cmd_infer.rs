//! `fhec infer [MODEL.onnx|PLAN] [--input FRAMES.npy] [--plaintext] [--json] [--output NAME]`: runs the
//! model frame by frame, encrypted (see `encrypted_infer`) or with `--plaintext` in the f64 reference
//! interpreter. Without a model it runs the bundled small navigation model on its bundled test frames.

use std::io::Write;
use std::path::PathBuf;

use fhec_ir::npy::read_npy;
use fhec_ir::{interpret, split_frames, Graph};
use serde_json::json;

use crate::encrypted_infer::{
    self, InferSettings, InferTarget, ScheduleArg, DEFAULT_KEY_WINDOW_MIB, DEFAULT_SCRATCH_POOL_MIB,
};
use crate::error::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The ONNX model (compiled in process) or a plan from `fhec compile`. Default: the bundled
    /// models/small/navigation.onnx (embedded in the binary).
    model: Option<PathBuf>,
    /// Frames as a float32 .npy array, [B, C, H, W] for a batch or [C, H, W] for one frame (in general
    /// [B, ...] or [...] of the model input's shape without its batch dimension). Default with the
    /// bundled model: its 16 bundled test frames.
    #[arg(long)]
    input: Option<PathBuf>,
    /// Run only the first N frames (default with the bundled model: 1 of its 16).
    #[arg(long, value_name = "N")]
    frames: Option<usize>,
    /// Run the plaintext reference interpreter (f64).
    #[arg(long)]
    plaintext: bool,
    /// Print one JSON object: {"model", "output", "shape", "outputs": [[values of frame 0], ...]}.
    #[arg(long)]
    json: bool,
    /// The graph output to report (default: the first).
    #[arg(long, value_name = "NAME")]
    output: Option<String>,
    /// Encrypted inference: accept a plan's TEST_INSECURE_* parameters (tests only).
    #[arg(long)]
    allow_insecure: bool,
    /// Encrypted inference: run independent instructions at once, or one after another.
    #[arg(long, value_enum, default_value_t = ScheduleArg::default())]
    schedule: ScheduleArg,
    /// Encrypted inference: most MiB of live ciphertexts the parallel schedule may hold (default:
    /// twice what the plan needs in order; it never holds less than that).
    #[arg(long, value_name = "MIB")]
    live_memory_mib: Option<u64>,
    /// Encrypted inference: most MiB of the plan's own rotation keys to hold at once (each is otherwise held from
    /// its first to its last use); beyond it the key used furthest in the future is dropped and read
    /// again when needed. The keys of the running instruction's hoist group are always held.
    #[arg(long, value_name = "MIB", default_value_t = DEFAULT_KEY_WINDOW_MIB)]
    key_window_mib: u64,
    /// Encrypted inference: most MiB of freed buffers the CKKS kernels keep for reuse between
    /// bootstraps (each bootstrap runs with the pool's full 768 MiB, which its working set needs).
    #[arg(long, value_name = "MIB", default_value_t = DEFAULT_SCRATCH_POOL_MIB)]
    scratch_pool_mib: u64,
    /// Measurement only: run the plan's sparse-slot bootstraps with the full-slot circuit (same plan
    /// and placement, one circuit's keys), to compare the two in one binary.
    #[arg(long, hide = true)]
    full_slot_bootstraps: bool,
}

pub fn run(args: Args) -> Result<(), CliError> {
    let Some(model) = args.model.as_deref() else {
        if args.input.is_some() {
            return Err(CliError::Usage(
                "--input needs a MODEL (or leave both out for the bundled model and frames)".into(),
            ));
        }
        if args.plaintext {
            return Err(CliError::Usage(
                "--plaintext needs a MODEL (the bundled default runs encrypted)".into(),
            ));
        }
        // One frame unless asked for more: at N = 2^16 with bootstrapping a frame takes many minutes.
        let mut settings = settings(&args, None);
        settings.max_frames = Some(args.frames.unwrap_or(1));
        return encrypted_infer::run(InferTarget::Bundled, &settings);
    };
    let Some(input) = args.input.as_deref() else {
        return Err(CliError::Usage(format!(
            "{}: --input FRAMES.npy is required with a model",
            model.display()
        )));
    };
    if !args.plaintext {
        let target = if model.extension().is_some_and(|e| e == "onnx") {
            InferTarget::Model(model)
        } else {
            InferTarget::Plan(model)
        };
        return encrypted_infer::run(target, &settings(&args, Some(input)));
    }
    let model_file = model.display().to_string();
    let frames_file = input.display().to_string();
    let graph = fhec_onnx::import_file(model)?;
    let output_index = select_output(&graph, &model_file, args.output.as_deref())?;
    let batch = read_npy(input).map_err(|e| CliError::ir(&frames_file, e))?;
    let mut frames = split_frames(&graph, &batch).map_err(|e| CliError::ir(&frames_file, e))?;
    if let Some(n) = args.frames {
        frames.truncate(n.max(1));
    }
    let mut results = Vec::with_capacity(frames.len());
    for frame in &frames {
        let mut outputs = interpret(&graph, std::slice::from_ref(frame))
            .map_err(|e| CliError::ir(&model_file, e))?;
        results.push(outputs.swap_remove(output_index));
    }
    let output = &graph.outputs()[output_index];
    let shape = graph
        .shape(output.value)
        .map_err(|e| CliError::ir(&model_file, e))?;
    let text = if args.json {
        let values: Vec<&[f64]> = results.iter().map(|t| t.data.as_slice()).collect();
        let body = json!({ "model": model_file, "output": output.name, "shape": shape, "outputs": values });
        format!("{body}\n")
    } else {
        let mut s = format!(
            "output \"{}\" (shape {:?} per frame), {} frame(s):\n",
            output.name,
            shape,
            results.len()
        );
        for (i, t) in results.iter().enumerate() {
            let values: Vec<String> = t.data.iter().map(|v| format!("{v:.6}")).collect();
            s.push_str(&format!("frame {i}: [{}]\n", values.join(", ")));
        }
        s
    };
    std::io::stdout().lock().write_all(text.as_bytes())?;
    Ok(())
}

fn settings<'a>(args: &Args, frames: Option<&'a std::path::Path>) -> InferSettings<'a> {
    InferSettings {
        frames,
        max_frames: args.frames,
        json: args.json,
        allow_insecure: args.allow_insecure,
        schedule: args.schedule.schedule(),
        live_bytes_limit: encrypted_infer::mib(args.live_memory_mib),
        key_window_bytes: encrypted_infer::mib(Some(args.key_window_mib)),
        scratch_pool_bytes: encrypted_infer::mib(Some(args.scratch_pool_mib)),
        full_slot_bootstraps: args.full_slot_bootstraps,
    }
}

/// The index of the graph output named `name`, or of the first output.
fn select_output(graph: &Graph, file: &str, name: Option<&str>) -> Result<usize, CliError> {
    let Some(name) = name else { return Ok(0) };
    graph
        .outputs()
        .iter()
        .position(|o| o.name == name)
        .ok_or_else(|| {
            let names: Vec<String> = graph
                .outputs()
                .iter()
                .map(|o| format!("\"{}\"", o.name))
                .collect();
            CliError::Usage(format!(
                "{file}: the model has no output \"{name}\"; its outputs are {}",
                names.join(", ")
            ))
        })
}
