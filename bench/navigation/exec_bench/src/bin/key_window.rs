//! What a byte budget on the key window costs, predicted from a plan: `key_window PLAN [--mib
//! 0,256,512,...]` prints, per budget, the plan's rotation keys read in order (first loads plus
//! reloads), the early drops, and the most key bytes held at once (`exec::key_window_loads`, which the
//! e2e tests check against the executor's counts), next to the unbounded window and the resident keys
//! (`exec::key_memory`). No keys are generated. Run with `cargo run --release --bin key_window -- PLAN`.

use fhec_ir::ckks_params::AllowInsecure;
use fhec_runtime::ckks::Parameters;
use fhec_runtime::exec::{key_memory, key_window_loads};
use serde_json::json;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let plan_path = args.next().ok_or("usage: key_window PLAN [--mib LIST]")?;
    let mut budgets: Vec<u64> = vec![0, 256, 512, 768, 1024, 1536];
    while let Some(flag) = args.next() {
        match flag.as_str() {
            "--mib" => {
                budgets = args
                    .next()
                    .ok_or("--mib needs a list")?
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?
            }
            _ => return Err(format!("unknown flag {flag}").into()),
        }
    }
    let plan = fhec_ir::plan::binary::read_any(&std::fs::read(&plan_path)?)?;
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly)?;
    let memory = key_memory(&plan, &params)?;
    // The circuit phases (the resident keys are the largest phase's).
    let phases: Vec<serde_json::Value> =
        fhec_runtime::exec::bootstraps::PlanBootstraps::new(&plan, &params)?
            .map(|set| {
                set.phases()
                    .iter()
                    .enumerate()
                    .map(|(p, phase)| {
                        json!({
                            "slots": phase.slots,
                            "last_bootstrap": phase.last_bootstrap,
                            "circuit_rotations": set.phase_rotations(p).len(),
                        })
                    })
                    .collect()
            })
            .unwrap_or_default();
    let unbounded = key_window_loads(&plan, &params, None)?;
    let mib = |b: u64| b as f64 / f64::from(1u32 << 20);
    let mut rows = Vec::new();
    for budget in budgets {
        let w = key_window_loads(&plan, &params, Some(budget << 20))?;
        rows.push(json!({
            "budget_mib": budget,
            "loads": w.loads,
            "evictions": w.evictions,
            "peak_mib": mib(w.peak_bytes),
            "peak_keys": w.peak_keys,
        }));
    }
    println!(
        "{}",
        json!({
            "resident_mib": mib(memory.resident_bytes),
            "circuit_phases": phases,
            "unbounded": {
                "loads": unbounded.loads,
                "peak_mib": mib(unbounded.peak_bytes),
                "peak_keys": unbounded.peak_keys,
            },
            "budgets": rows,
        })
    );
    Ok(())
}
