//! Sequential vs parallel execution of one plan with independent ciphertexts, in the same run.
//!
//! Run: `bench/navigation/exec_bench.sh [--preset N16_L30] [--chains 4] [--depth 6] [--reps 5]`
//! (or `cargo run --release --manifest-path bench/navigation/exec_bench/Cargo.toml -- ...`).
//!
//! The plan is `fhec_runtime::exec::synthetic::independent_chains`: per ciphertext a hoisted-rotation
//! linear layer and `depth` squarings, the shape of a multi-ciphertext tensor through a linear layer
//! and its per-ciphertext activation. Keys and inputs are made once; then each repetition runs every
//! configuration once, in turn (so that machine load hits all of them alike):
//! - `sequential_1_thread`: in order on a one-thread pool (no parallelism at all: the baseline);
//! - `sequential`: in order on the full pool (rayon over RNS limbs inside each operation);
//! - `parallel`: `Schedule::Parallel` as wide as the pool, on the full pool (independent instructions
//!   at once, and limbs inside each).
//!
//! Prints one JSON object: per configuration the median seconds and all samples, the ratios to
//! `sequential`, peak live ciphertexts, widest batch; it checks that every run gives the same
//! ciphertexts. Test-only presets are accepted (a benchmark protects no data).

use std::time::Instant;

use fhec_ir::ckks_params::{AllowInsecure, CkksParamsLiteral};
use fhec_runtime::ckks::{Ciphertext, Parameters};
use fhec_runtime::exec::synthetic::{independent_chains, CHAIN_WIDTH};
use fhec_runtime::exec::{
    encrypt_inputs, generate_keys, ExecOptions, ExecStats, PlanExecutor, Schedule,
};
use serde_json::json;

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut preset = "N16_L30".to_string();
    let mut chains = 4usize;
    let mut depth = 6usize;
    let mut reps = 5usize;
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        let mut value = || args.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--preset" => preset = value()?,
            "--chains" => chains = value()?.parse()?,
            "--depth" => depth = value()?.parse()?,
            "--reps" => reps = value()?.parse()?,
            _ => return Err(format!("unknown flag {flag}").into()),
        }
    }
    let literal = CkksParamsLiteral::preset(&preset)?;
    let plan = independent_chains(literal, chains, depth, "exec-bench");
    fhec_ir::plan::verify(&plan)?;
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly)?;
    let keygen_start = Instant::now();
    let keys = generate_keys(&plan, &params, None)?;
    let keygen_seconds = keygen_start.elapsed().as_secs_f64();
    let x: Vec<f64> = (0..chains * CHAIN_WIDTH)
        .map(|i| 0.9 * (i as f64 * 0.37).cos())
        .collect();
    let inputs = encrypt_inputs(&plan, &params, &keys.public, &[x])?;
    let executor = PlanExecutor::new(&plan, &params, keys.eval)?;

    let threads = rayon::current_num_threads();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let full = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let configs: [(&str, &rayon::ThreadPool, Schedule); 3] = [
        ("sequential_1_thread", &one, Schedule::Sequential),
        ("sequential", &full, Schedule::Sequential),
        ("parallel", &full, Schedule::Parallel { width: threads }),
    ];
    let mut samples: Vec<Vec<f64>> = vec![Vec::new(); configs.len()];
    let mut last_stats: Vec<Option<ExecStats>> = vec![None; configs.len()];
    let mut reference: Option<Vec<Vec<Ciphertext>>> = None;
    for rep in 0..reps {
        for (k, (name, pool, schedule)) in configs.iter().enumerate() {
            let cts = inputs.clone();
            let options = ExecOptions {
                schedule: *schedule,
                ..ExecOptions::default()
            };
            let start = Instant::now();
            let out = pool.install(|| executor.run(cts, &options))?;
            let seconds = start.elapsed().as_secs_f64();
            match &reference {
                None => reference = Some(out.outputs.clone()),
                Some(r) if r != &out.outputs => {
                    return Err(format!("{name} (rep {rep}) gave other ciphertexts").into())
                }
                Some(_) => {}
            }
            eprintln!("rep {rep} {name}: {seconds:.3} s");
            samples[k].push(seconds);
            last_stats[k] = Some(out.stats);
        }
    }
    let base = median(&samples[1]);
    let rows: Vec<_> = configs
        .iter()
        .zip(&samples)
        .zip(&last_stats)
        .map(|(((name, pool, schedule), s), st)| {
            let m = median(s);
            json!({
                "config": name,
                "threads": pool.current_num_threads(),
                "schedule": format!("{schedule:?}"),
                "median_seconds": m,
                "samples": s,
                "ratio_to_sequential": m / base,
                "peak_live_ciphertexts": st.as_ref().map(|s| s.peak_live_ciphertexts),
                "sequential_peak_live_ciphertexts": st.as_ref().map(|s| s.sequential_peak_live_ciphertexts),
                "widest_batch": st.as_ref().map(|s| s.widest_batch),
            })
        })
        .collect();
    let report = json!({
        "plan": format!("independent_chains({preset}, chains {chains}, depth {depth})"),
        "instructions": plan.instrs.len(),
        "log_n": plan.params.log_n,
        "reps": reps,
        "keygen_seconds": keygen_seconds,
        "same_ciphertexts": true,
        "configs": rows,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
