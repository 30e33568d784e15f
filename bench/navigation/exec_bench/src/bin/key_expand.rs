//! Where a switching key's load goes, in process, without a key file: `key-expand [--preset NAME]
//! [--level L] [--reps R]` makes one Galois key of the preset (default BOOT_N16_L14) at level L
//! (default 14, a window key of a plan at that preset), serialises it as eval.keys stores it, and
//! times, each the median of R (default 3) repetitions on one thread and then on the rayon pool:
//! - `checksum`: the word-wise FNV-1a the container and the CKKS file each run over the item once;
//! - `from_bytes`: `EvaluationKeys::from_bytes` (header and checksum, the b halves parsed and their
//!   residues checked, the seeded a halves expanded): what a load costs besides the file read;
//! - `expand`: the a halves alone (`uniform_poly_from_seed` per digit);
//! - `chacha{8,12,20}`: a raw `fill_bytes` of the same number of bytes by each ChaCha variant (what
//!   a faster expansion could at best reach).
//!
//! Prints one JSON object. Needs about three keys' memory (0.1-0.3 GiB at 2^16), so no heavy lock.

use std::time::Instant;

use fhec_ir::ckks_params::AllowInsecure;
use fhec_runtime::ckks::sampling::uniform_poly_from_seed;
use fhec_runtime::ckks::{EvaluationKeys, KeyGenerator, Parameters};
use rand_chacha::rand_core::{RngCore, SeedableRng};
use serde_json::json;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn timed(reps: usize, mut f: impl FnMut()) -> f64 {
    median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn fnv(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for c in bytes.chunks_exact(8) {
        let mut w = [0u8; 8];
        w.copy_from_slice(c);
        h = (h ^ u64::from_le_bytes(w)).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let (mut preset, mut level, mut reps) = ("BOOT_N16_L14".to_string(), 14usize, 3usize);
    while let Some(flag) = args.next() {
        let mut value = || args.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--preset" => preset = value()?,
            "--level" => level = value()?.parse()?,
            "--reps" => reps = value()?.parse::<usize>()?.max(1),
            _ => return Err(format!("unknown flag {flag}").into()),
        }
    }
    // A bootstrapping preset's chain, or a plain CKKS preset.
    let params = match fhec_runtime::bootstrap::params::BootstrapPreset::named(&preset) {
        Ok(p) => Parameters::new(&p.literal, AllowInsecure::YesForTestsOnly)?,
        Err(_) => Parameters::preset(&preset, AllowInsecure::YesForTestsOnly)?,
    };
    let mut kg = KeyGenerator::new(&params)?;
    // One key (the relinearisation key: a switching key like any Galois key) at `level`.
    let single = kg.evaluation_keys_up_to(&[], false, level);
    let bytes = single.to_bytes();
    drop(single);
    // A twin of the same shape for the figures (the key inside `bytes` is not public).
    let (digits, q_len, p_len, expanded_bytes) = {
        let k = kg.relin_key_up_to(level);
        (
            k.digits(),
            k.max_level() + 1,
            params.p().len(),
            k.size_bytes(),
        )
    };
    // The expansion's cost does not depend on the seed.
    let seed = [7u8; 32];
    let a_bytes = digits * (q_len + p_len) * params.n() * 8;
    let mut rows = serde_json::Map::new();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    for (name, threads) in [
        ("one_thread", 1usize),
        ("pool", rayon::current_num_threads()),
    ] {
        let run = |f: &mut (dyn FnMut() + Send)| {
            if threads == 1 {
                pool.install(|| timed(reps, f))
            } else {
                timed(reps, f)
            }
        };
        let checksum = run(&mut || {
            std::hint::black_box(fnv(&bytes));
        });
        let from_bytes = run(&mut || {
            std::hint::black_box(
                EvaluationKeys::from_bytes(&params, &bytes).map(|k| k.has_relin()),
            )
            .ok();
        });
        let expand = run(&mut || {
            for d in 0..digits {
                std::hint::black_box(uniform_poly_from_seed(
                    params.ring(),
                    &seed,
                    d as u64,
                    q_len,
                    p_len,
                ));
            }
        });
        let mut buf = vec![0u8; a_bytes];
        let chacha8 = run(&mut || {
            rand_chacha::ChaCha8Rng::from_seed(seed).fill_bytes(&mut buf);
        });
        let chacha12 = run(&mut || {
            rand_chacha::ChaCha12Rng::from_seed(seed).fill_bytes(&mut buf);
        });
        let chacha20 = run(&mut || {
            rand_chacha::ChaCha20Rng::from_seed(seed).fill_bytes(&mut buf);
        });
        rows.insert(
            name.into(),
            json!({
                "threads": threads, "checksum": checksum, "from_bytes": from_bytes, "expand": expand,
                "chacha8": chacha8, "chacha12": chacha12, "chacha20": chacha20,
            }),
        );
    }
    let v = json!({
        "preset": preset, "level": level, "digits": digits, "q_len": q_len, "p_len": p_len,
        "stored_bytes": bytes.len(), "expanded_bytes": expanded_bytes, "a_bytes": a_bytes,
        "seconds": rows,
    });
    println!("{}", serde_json::to_string_pretty(&v)?);
    Ok(())
}
