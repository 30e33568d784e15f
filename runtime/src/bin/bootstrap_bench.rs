//! Prints the bootstrapping benchmark rows as JSON (our side of `fhec bench bootstrap --json`).
//!
//! Run: `cargo run --release -p fhec-runtime --bin bootstrap_bench -- [--preset BOOT_N16_L10]
//!       [--threads 1,2] [--reps 3] [--plan] [--profile] [--one-process]`
//! `--profile` runs one bootstrap on the first thread count and prints the per-operation profile.
//! `--encode` times one diagonal's encoding at the top level by each path (thread CPU, median of 7).
//! `--ab-evalmod` times EvalMod with its doublings multiplied (input at q_l, session 8) against
//! relabelled (input at 2 q_l, session 9), and (sparse presets) the trace against its session 7 chain, in
//! one process, alternating, on the first thread count (`bench::evalmod_trace_ab`; ~1.3 GiB at 2^16).
//! `--pair` times the paired bootstrap of two ciphertexts against two single bootstraps of them in one
//! process, alternating, on the first thread count, with both outputs' precision (`bench::pair_ab`).
//! `--plan` prints the circuit (depth, rotations, diagonals, key size) without generating keys. Test-only
//! presets (`TEST_INSECURE_*`) are accepted here because a benchmark never protects data.
//! The timed rows run the server side in a second process of this executable (`--serve DIR`, which
//! loads the keys and the input the client side wrote into DIR, bootstraps and prints its report as
//! JSON), so that `peak_rss_bytes` is a server's; `--one-process` keeps everything in one process.

use fhec_ir::ckks_params::AllowInsecure;
use fhec_runtime::bootstrap::bench::{
    bootstrap_one_process, bootstrap_ours, bootstrap_profile, peak_rss_bytes, rss_bytes, serve,
    ServerCommand,
};
use fhec_runtime::bootstrap::profile::totals;
use fhec_runtime::bootstrap::{BootstrapCircuit, BootstrapPreset};
use fhec_runtime::ckks::Parameters;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut preset = fhec_runtime::bootstrap::params::BOOT_N16.to_string();
    let mut threads = vec![1usize, 2];
    let mut reps = 3usize;
    let mut plan_only = false;
    let mut profile = false;
    let mut encode = false;
    let mut ab_evalmod = false;
    let mut one_process = false;
    let mut pair = false;
    let mut serve_dir: Option<std::path::PathBuf> = None;
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        match flag.as_str() {
            "--plan" => plan_only = true,
            "--one-process" => one_process = true,
            "--pair" => pair = true,
            "--serve" => serve_dir = Some(args.next().ok_or("--serve needs a directory")?.into()),
            "--profile" => profile = true,
            "--encode" => encode = true,
            "--ab-evalmod" => ab_evalmod = true,
            "--preset" => preset = args.next().ok_or("--preset needs a value")?,
            "--threads" => {
                threads = args
                    .next()
                    .ok_or("--threads needs a value")?
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?
            }
            "--reps" => reps = args.next().ok_or("--reps needs a value")?.parse()?,
            _ => return Err(format!("unknown flag {flag}").into()),
        }
    }
    let allow = if preset.starts_with("TEST_INSECURE_") {
        AllowInsecure::YesForTestsOnly
    } else {
        AllowInsecure::No
    };
    if let Some(dir) = serve_dir {
        let report = serve(&dir, &preset, &threads, reps, allow)?;
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    if plan_only {
        let p = BootstrapPreset::named(&preset)?;
        let start_rss = rss_bytes();
        let params = Parameters::new(&p.literal, allow)?;
        let params_rss = rss_bytes();
        let circuit = BootstrapCircuit::new(&params, &p.boot)?;
        let (circuit_rss, peak) = (rss_bytes(), peak_rss_bytes());
        let mib = |b: u64| b as f64 / f64::from(1u32 << 20);
        println!(
            "resident MiB: process {:.0}, parameters +{:.0}, circuit +{:.0} (diagonals {:.0}); peak {:.0}",
            mib(start_rss),
            mib(params_rss.saturating_sub(start_rss)),
            mib(circuit_rss.saturating_sub(params_rss)),
            mib(circuit.diagonal_bytes() as u64),
            mib(peak)
        );
        let limbs = params.q().len() + params.p().len();
        let key_mb = (params.dnum() * 2 * limbs * params.n() * 8) as f64 / (1 << 20) as f64;
        let rotations = circuit.rotations();
        println!(
            "{preset}: log2 QP {:.1}, depth {}, levels left {}, {} rotation keys + conjugation + relinearisation \
             of {key_mb:.1} MiB each ({:.2} GiB), {} diagonals per bootstrap, EvalMod max error 2^{:.1}",
            params.log_qp(),
            circuit.depth(),
            circuit.output_level(),
            rotations.len(),
            (rotations.len() + 3) as f64 * key_mb / 1024.0,
            circuit.diagonal_count(),
            circuit.evalmod().max_error(20_000).log2(),
        );
        // The same keys cut to the levels the circuit uses them at (what key generation makes).
        let levels = circuit.key_levels();
        let at = |level: usize| {
            (params.digits_at(level) * 2 * (level + 1 + params.p().len()) * params.n() * 8) as f64
        };
        let cut: f64 = levels.rotations.values().map(|&l| at(l)).sum::<f64>()
            + at(levels.conjugation)
            + at(levels.relinearization)
            + at(params.max_level());
        println!(
            "keys at the levels they serve (+ the switch back from the sparse secret at the top): \
             {:.2} GiB; conjugation and relinearisation at level {}, rotations (step: level) {:?}",
            cut / (1u64 << 30) as f64,
            levels.conjugation,
            rotations
                .iter()
                .map(|&k| {
                    let g = fhec_runtime::ring::automorphism::galois_element_for_rotation(
                        k,
                        params.n(),
                    );
                    (k, levels.rotations.get(&g).copied().unwrap_or(0))
                })
                .collect::<Vec<_>>()
        );
        println!("rotations: {rotations:?}");
        println!(
            "key switches per bootstrap: {} (EvalMod relinearisations {}); transforms (giant step, key \
             switches): {:?}",
            circuit.key_switch_count(),
            circuit.evalmod().relinearizations(),
            circuit.transform_shapes()
        );
        return Ok(());
    }
    if ab_evalmod {
        let t = threads.first().copied().unwrap_or(1);
        let (sides, evalmod_diff, trace_diff) =
            fhec_runtime::bootstrap::bench::evalmod_trace_ab(&preset, t, reps, allow)?;
        println!(
            "{preset}, {t} thread(s), {reps} alternating repetitions (medians); largest output \
             difference old/new: EvalMod {evalmod_diff:.3e}, trace {trace_diff:.3e}"
        );
        for s in &sides {
            println!(
                "{:<58} wall {:>9.1} ms  cpu {:>9.1} ms  ({} runs)",
                s.name, s.wall_ms, s.cpu_ms, s.runs
            );
        }
        for pair in sides.chunks(2) {
            if let [old, new] = pair {
                println!(
                    "{} / {}: wall {:.3}, cpu {:.3}",
                    new.name,
                    old.name,
                    new.wall_ms / old.wall_ms,
                    new.cpu_ms / old.cpu_ms
                );
            }
        }
        return Ok(());
    }
    if pair {
        let t = threads.first().copied().unwrap_or(1);
        let ab = fhec_runtime::bootstrap::bench::pair_ab(&preset, t, reps, allow, true)?;
        let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
        println!(
            "{preset}, {t} thread(s), {reps} alternating repetitions (medians); peak RSS of a warm-up \
             round: two singles {:.2} GiB, pair {:.2} GiB; the pair's own diagonals {:.1} MiB",
            gib(ab.peak_singles),
            gib(ab.peak_pair),
            ab.pair_diagonal_bytes as f64 / f64::from(1u32 << 20)
        );
        for s in &ab.sides {
            println!(
                "{:<24} wall {:>9.1} ms  cpu {:>9.1} ms  ({} runs)",
                s.name, s.wall_ms, s.cpu_ms, s.runs
            );
        }
        if let [singles, paired] = &ab.sides[..] {
            println!(
                "pair / two singles: wall {:.3}, cpu {:.3}",
                paired.wall_ms / singles.wall_ms,
                paired.cpu_ms / singles.cpu_ms
            );
        }
        for (side, out, mean, worst) in &ab.precision {
            println!("{side:<24} output {out}: {mean:.2} bits mean, {worst:.2} bits worst slot");
        }
        for (name, s) in &ab.pair_phases {
            println!("pair phase {name:<16} {:>9.1} ms", s * 1e3);
        }
        for (name, s) in &ab.single_phases {
            println!("single phase {name:<16} {:>9.1} ms", s * 1e3);
        }
        return Ok(());
    }
    if encode {
        return encode_costs(&preset, allow, threads.first().copied().unwrap_or(1));
    }
    if profile {
        let t = threads.first().copied().unwrap_or(1);
        let (phases, entries, bits, memory) = bootstrap_profile(&preset, t, allow, true)?;
        println!("{preset}, {t} thread(s), precision {bits:.2} bits");
        let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
        println!(
            "memory GiB: keys {:.2}, stored diagonals {:.2}, key generation peak {:.2}, resident before \
             the bootstrap {:.2}, peak during the bootstrap {:.2}",
            gib(memory.keys),
            gib(memory.diagonals),
            gib(memory.keygen_peak),
            gib(memory.before_bootstrap),
            gib(memory.bootstrap_peak)
        );
        for (name, s) in &phases {
            println!("phase {name:<18} {:>9.1} ms", s * 1e3);
        }
        println!(
            "{:<16} {:<44} {:>5} {:>6} {:>10} {:>10}",
            "phase", "op", "level", "count", "wall_ms", "cpu_ms"
        );
        for e in &entries {
            println!(
                "{:<16} {:<44} {:>5} {:>6} {:>10.1} {:>10.1}",
                e.phase, e.op, e.level, e.count, e.ms, e.cpu_ms
            );
        }
        println!("totals per phase and op:");
        for e in totals(&entries) {
            println!(
                "{:<16} {:<44} {:>5} {:>6} {:>10.1} {:>10.1}",
                e.phase, e.op, "all", e.count, e.ms, e.cpu_ms
            );
        }
        return Ok(());
    }
    let rows = if one_process {
        bootstrap_one_process(&preset, &threads, reps, allow, true)?
    } else {
        // The server half is this very executable (not a `bootstrap_bench` beside it: a renamed copy,
        // such as a baseline binary, must time its own server).
        let server = std::env::current_exe().ok().map(|program| ServerCommand {
            program,
            args: Vec::new(),
        });
        bootstrap_ours(&preset, &threads, reps, allow, true, server)?
    };
    println!("{}", serde_json::to_string(&rows)?);
    Ok(())
}

/// Thread-CPU milliseconds of `f`, median of 7 runs (one-thread pool: the work stays on this thread).
fn median_cpu_ms(mut f: impl FnMut()) -> f64 {
    let mut v: Vec<f64> = (0..7)
        .map(|_| {
            let t = cpu_time::ThreadTime::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[3]
}

/// The cost of one full-packing diagonal at the top level: the old per-use encoding against the FFT
/// done once and the per-use rounding, reduction and NTTs (over Q_l and over Q_l P).
fn encode_costs(
    preset: &str,
    allow: AllowInsecure,
    threads: usize,
) -> Result<(), Box<dyn std::error::Error>> {
    use fhec_runtime::ckks::Encoder;
    use num_complex::Complex64;
    let p = BootstrapPreset::named(preset)?;
    let params = Parameters::new(&p.literal, allow)?;
    let encoder = Encoder::new(&params);
    let slots = params.max_slots();
    let level = params.max_level();
    let scale = 2f64.powi(60);
    let values: Vec<Complex64> = (0..slots)
        .map(|i| Complex64::from_polar(0.5, i as f64 * 0.37))
        .collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    pool.install(|| -> Result<(), fhec_runtime::error::RuntimeError> {
        let coeffs = encoder.slot_coefficients(&values, slots)?;
        let old = median_cpu_ms(|| {
            let _ = encoder.encode_complex(&values, slots, level, scale);
        });
        let fft = median_cpu_ms(|| {
            let _ = encoder.slot_coefficients(&values, slots);
        });
        let q = median_cpu_ms(|| {
            let _ = encoder.encode_slot_coefficients(&coeffs, level, scale, false);
        });
        let qp = median_cpu_ms(|| {
            let _ = encoder.encode_slot_coefficients(&coeffs, level, scale, true);
        });
        let sub = fhec_runtime::bootstrap::subring::SubringNtt::new(&params)?;
        let short = encoder.slot_coefficients(&values[..32], 32)?;
        let direct = median_cpu_ms(|| {
            let _ = sub.encode(&short, level, scale);
        });
        let short_ntt = median_cpu_ms(|| {
            let _ = encoder.encode_slot_coefficients(&short, level, scale, false);
        });
        let medium = encoder.slot_coefficients(&values[..1024], 1024)?;
        let medium_direct = median_cpu_ms(|| {
            let _ = sub.encode(&medium, level, scale);
        });
        println!(
            "{preset}, {threads} thread(s), N = {}, {} slots, level {level} ({} limbs, P {}), thread CPU ms \
             (median of 7): encode_complex {old:.1}; special IFFT {fft:.1}; from coefficients over Q_l {q:.1}, \
             over Q_l P {qp:.1}; period-32 diagonal by NTT {short_ntt:.1}, evaluated directly {direct:.1}; \
             period-1024 evaluated directly {medium_direct:.1}",
            params.n(),
            slots,
            level + 1,
            params.p().len()
        );
        Ok(())
    })?;
    Ok(())
}
