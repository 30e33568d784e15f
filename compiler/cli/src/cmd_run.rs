//! `fhec run PLAN --eval-keys DIR/eval.keys --input IN.ct -o OUT.ct`: the server side. It takes the
//! evaluation keys and ciphertexts only; there is no option for a secret key, and nothing it calls can
//! decrypt.

use std::path::PathBuf;

use fhec_runtime::exec::files::{
    ciphertexts_from_bytes, ciphertexts_to_bytes, eval_keys_with_bootstrap_from_bytes, FileKind,
};
use fhec_runtime::exec::{progress_bar, ExecOptions, PlanExecutor};

use crate::encrypted_infer::{exec_err, peak_rss_bytes, write_atomic, BoundPlan, ScheduleArg};
use crate::error::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The plan written by `fhec compile`.
    plan: PathBuf,
    /// The evaluation keys from `fhec keygen`.
    #[arg(long)]
    eval_keys: PathBuf,
    /// The encrypted inputs from `fhec encrypt`.
    #[arg(long)]
    input: PathBuf,
    /// Where to write the encrypted outputs.
    #[arg(short = 'o', long = "output")]
    output: PathBuf,
    /// Accept the plan's TEST_INSECURE_* parameters (tests only).
    #[arg(long)]
    allow_insecure: bool,
    /// Print the run's statistics as JSON (no progress bar).
    #[arg(long)]
    json: bool,
    /// Run independent instructions at once, or one after another.
    #[arg(long, value_enum, default_value_t = ScheduleArg::default())]
    schedule: ScheduleArg,
}

pub fn run(args: Args) -> Result<(), CliError> {
    let bound = BoundPlan::load(&args.plan, args.allow_insecure)?;
    // The bootstrapping keys, when the plan bootstraps (an error if the file lacks them).
    let (keys, bootstrap) = bound.read(
        &args.eval_keys,
        "evaluation keys",
        eval_keys_with_bootstrap_from_bytes,
    )?;
    let inputs = bound.read(
        &args.input,
        "encrypted inputs",
        |plan, params, bytes, file| {
            ciphertexts_from_bytes(FileKind::InputCiphertexts, plan, params, bytes, file)
        },
    )?;
    let BoundPlan { plan, params } = bound;
    let executor =
        PlanExecutor::with_bootstrap(&plan, &params, keys, bootstrap).map_err(exec_err)?;
    let pb = progress_bar(plan.instrs.len() as u64, "run", args.json);
    let out = executor
        .run(
            inputs,
            &ExecOptions {
                keep_blocks: false,
                progress: Some(pb.clone()),
                schedule: args.schedule.schedule(),
            },
        )
        .map_err(exec_err)?;
    pb.finish_and_clear();
    let bytes = ciphertexts_to_bytes(FileKind::OutputCiphertexts, &plan, &out.outputs);
    write_atomic(&args.output, &bytes)?;
    let s = &out.stats;
    if args.json {
        let v = serde_json::json!({
            "output": args.output.display().to_string(),
            "instructions": s.instructions,
            "seconds": s.seconds,
            "rotations": s.rotations,
            "hoisted_rotations": s.hoisted_rotations,
            "bootstraps": s.bootstraps,
            "plaintexts_encoded": s.plaintexts_encoded,
            "peak_live_ciphertexts": s.peak_live_ciphertexts,
            "schedule": format!("{:?}", args.schedule),
            "peak_rss_bytes": peak_rss_bytes(),
        });
        println!("{v}");
    } else {
        println!(
            "ran {} instructions in {:.2} s ({} rotations, {} hoisted; peak {} live ciphertexts); outputs: {} ({} bytes)",
            s.instructions,
            s.seconds,
            s.rotations,
            s.hoisted_rotations,
            s.peak_live_ciphertexts,
            args.output.display(),
            bytes.len()
        );
    }
    Ok(())
}
