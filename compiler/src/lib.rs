//! fhec-compiler: passes that turn the tensor IR into a CKKS ciphertext-op plan.
//!
//! Entry point: [`compile`]. The passes (one file each under `passes/`) run in the order of
//! [`pass::pipeline`]`("default")`, with the graph and (once managed) the plan verified after each.
//! See docs/compiler.md for the passes, the packing and the reasons behind them.

pub mod bootstrap_cost;
pub mod cost;
pub mod error;
pub mod lower;
pub mod pass;
pub mod passes;
pub mod report;
pub mod state;
pub mod testutil;

pub use error::CompileError;
pub use report::{predict_errors, CompileReport};
pub use state::{CompileOptions, CompileState, ConvStrategy, ReluMethod};

use fhec_ir::plan::Plan;
use fhec_ir::{Graph, Tensor};

/// What a compilation produced.
#[derive(Debug)]
pub struct CompileOutput {
    pub plan: Plan,
    pub report: CompileReport,
    /// (pass name, printed state) after each pass, when asked for.
    pub printed: Vec<(String, String)>,
    pub state: CompileState,
}

/// FNV-1a 64-bit digest of the model bytes and the options text, as 16 hex digits (an identity check
/// between plans and keys, not a cryptographic hash).
pub fn fingerprint(model: &[u8], options: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in model.iter().chain(options.as_bytes()) {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// Runs the given passes (None: the default pipeline) and returns the state after the last one, with
/// the printed state after each pass when asked for. A partial pipeline stops wherever it stops.
pub fn run_pipeline(
    graph: Graph,
    options: CompileOptions,
    calibration: Vec<Vec<Tensor>>,
    passes: Option<&[&str]>,
    print_after_all: bool,
) -> Result<(CompileState, Vec<(String, String)>), CompileError> {
    let names: Vec<&str> = match passes {
        Some(p) => p.to_vec(),
        None => pass::pipeline("default").unwrap_or_default(),
    };
    let list = pass::passes_by_name(&names)?;
    let mut state = CompileState::new(graph, options, calibration);
    let mut printed = Vec::new();
    let mut print_err = None;
    pass::run_passes(&mut state, &list, |name, st| {
        if print_after_all {
            match pass::print_state(st) {
                Ok(t) => printed.push((name.to_string(), t)),
                Err(e) => print_err = Some(e),
            }
        }
    })?;
    match print_err {
        Some(e) => Err(e),
        None => Ok((state, printed)),
    }
}

/// Compiles `graph` with the given passes (None: the default pipeline), which must produce a managed
/// plan; returns it with its report.
pub fn compile(
    graph: Graph,
    options: CompileOptions,
    calibration: Vec<Vec<Tensor>>,
    passes: Option<&[&str]>,
    print_after_all: bool,
) -> Result<CompileOutput, CompileError> {
    let (mut state, printed) = run_pipeline(graph, options, calibration, passes, print_after_all)?;
    let plan = state.plan.take().ok_or(CompileError::MissingState {
        pass: "compile",
        what: "a plan",
        needs: "lower",
    })?;
    if !state.managed {
        return Err(CompileError::MissingState {
            pass: "compile",
            what: "a managed plan",
            needs: "manage-scales",
        });
    }
    // build_report verifies the plan once more before simulating it.
    let report = report::build_report(&state, &plan)?;
    Ok(CompileOutput {
        plan,
        report,
        printed,
        state,
    })
}
