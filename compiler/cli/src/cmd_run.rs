//! `fhec run PLAN --eval-keys DIR/eval.keys --input IN.ct -o OUT.ct`: the server side. It takes the
//! evaluation keys and ciphertexts only; there is no option for a secret key, and nothing it calls can
//! decrypt.

use std::path::PathBuf;

use fhec_runtime::exec::files::{
    ciphertexts_from_bytes_in, ciphertexts_to_bytes_in, EvalKeyFile, FileKind,
};
use fhec_runtime::exec::{progress_bar, ExecOptions, PlanExecutor};

use crate::encrypted_infer::{
    exec_err, key_load_line, mib, op_seconds_line, peak_rss_bytes, write_atomic, BoundPlan,
    ScheduleArg, DEFAULT_KEY_WINDOW_MIB, DEFAULT_SCRATCH_POOL_MIB,
};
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
    /// Most MiB of live ciphertexts the parallel schedule may hold (default: twice what the plan needs
    /// in order; it never holds less than that).
    #[arg(long, value_name = "MIB")]
    live_memory_mib: Option<u64>,
    /// Most MiB of the plan's own rotation keys to hold at once (each is otherwise held from
    /// its first to its last use); beyond it the key used furthest in the future is dropped and read
    /// again when needed. The keys of the running instruction's hoist group are always held.
    #[arg(long, value_name = "MIB", default_value_t = DEFAULT_KEY_WINDOW_MIB)]
    key_window_mib: u64,
    /// Most MiB of freed buffers the CKKS kernels keep for reuse between bootstraps (each bootstrap
    /// runs with the pool's full 768 MiB, which its working set needs; between them idle buffers
    /// would count in the server's peak). The ciphertexts do not depend on it.
    #[arg(long, value_name = "MIB", default_value_t = DEFAULT_SCRATCH_POOL_MIB)]
    scratch_pool_mib: u64,
}

pub fn run(args: Args) -> Result<(), CliError> {
    // Before anything large is allocated: resident memory then follows what the server uses.
    fhec_runtime::exec::memory::disable_transparent_huge_pages();
    let bound = BoundPlan::load(&args.plan, args.allow_insecure)?;
    let (keyset, inputs) = bound.read(
        &args.input,
        "encrypted inputs",
        |plan, params, bytes, file| {
            ciphertexts_from_bytes_in(FileKind::InputCiphertexts, plan, params, bytes, file)
        },
    )?;
    let BoundPlan { plan, params } = bound;
    // The keys are checked whole here (index, every key's checksum, the bootstrapping section when the
    // plan bootstraps); the plan's own rotation keys are then read when first needed and dropped after
    // their last use.
    let keys = EvalKeyFile::open(&args.eval_keys, &plan, &params).map_err(exec_err)?;
    keys.keyset()
        .check(keys.name(), keyset, &args.input.display().to_string())
        .map_err(exec_err)?;
    let executor = PlanExecutor::from_key_file(&plan, &params, keys).map_err(exec_err)?;
    let pb = progress_bar(plan.instrs.len() as u64, "run", args.json);
    let out = executor
        .run(
            inputs,
            &ExecOptions {
                keep_blocks: false,
                progress: Some(pb.clone()),
                schedule: args.schedule.schedule(),
                live_bytes_limit: mib(args.live_memory_mib),
                key_window_bytes: mib(Some(args.key_window_mib)),
                scratch_pool_bytes: mib(Some(args.scratch_pool_mib)),
            },
        )
        .map_err(exec_err)?;
    pb.finish_and_clear();
    let bytes = ciphertexts_to_bytes_in(FileKind::OutputCiphertexts, &plan, keyset, &out.outputs);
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
            "peak_live_bytes": s.peak_live_bytes,
            "sequential_peak_live_bytes": s.sequential_peak_live_bytes,
            "resident_key_bytes": s.resident_key_bytes,
            "key_loads": s.key_loads,
            "key_load_seconds": s.key_load_seconds,
            "peak_window_keys": s.peak_window_keys,
            "peak_window_key_bytes": s.peak_window_key_bytes,
            "key_evictions": s.key_evictions,
            "peak_cached_plaintexts": s.peak_cached_plaintexts,
            "circuit_key_swaps": s.circuit_key_swaps,
            "circuit_key_swap_seconds": s.circuit_key_swap_seconds,
            "circuit_keys_kept": s.circuit_keys_kept,
            "circuit_keys_read": s.circuit_keys_read,
            "fused_sums": s.fused_sums,
            "fused_products": s.fused_products,
            "fused_fallbacks": s.fused_fallbacks,
            "in_place_ops": s.in_place_ops,
            "fused_mul_rescales": s.fused_mul_rescales,
            "paired_bootstraps": s.paired_bootstraps,
            "op_seconds": s.op_seconds,
            "peak_rss_snapshot": s.peak_rss,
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
        println!("{}", key_load_line(s));
        println!("{}", op_seconds_line(&s.op_seconds));
    }
    Ok(())
}
