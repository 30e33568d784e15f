//! What reading evaluation keys costs: `key-load PLAN EVAL_KEYS [--keys K]` opens the file as the
//! server does (index, every item's checksum) and then reads K of its switching keys one at a time
//! (item read, checksum, CKKS checks, the seeded half expanded), dropping each, so it needs one key's
//! memory. Prints one JSON object: open seconds, per-key seconds and bytes (stored and expanded), and
//! the expanded bytes per second. Run with `cargo run --release --bin key-load -- PLAN EVAL_KEYS`.

use std::path::Path;
use std::time::Instant;

use fhec_ir::ckks_params::AllowInsecure;
use fhec_runtime::ckks::Parameters;
use fhec_runtime::exec::files::EvalKeyFile;
use serde_json::json;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let plan_path = args
        .next()
        .ok_or("usage: key-load PLAN EVAL_KEYS [--keys K]")?;
    let keys_path = args
        .next()
        .ok_or("usage: key-load PLAN EVAL_KEYS [--keys K]")?;
    let mut count = 8usize;
    while let Some(flag) = args.next() {
        match flag.as_str() {
            "--keys" => count = args.next().ok_or("--keys needs a value")?.parse()?,
            _ => return Err(format!("unknown flag {flag}").into()),
        }
    }
    let plan = fhec_ir::plan::binary::read_any(&std::fs::read(&plan_path)?)?;
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly)?;
    let start = Instant::now();
    let file = EvalKeyFile::open(Path::new(&keys_path), &plan, &params)?;
    let open_seconds = start.elapsed().as_secs_f64();
    let tags: Vec<u64> = file.tags().take(count).collect();
    let mut rows = Vec::new();
    let (mut seconds, mut expanded) = (0.0, 0u64);
    for tag in tags {
        let t = Instant::now();
        let key = file.load(tag)?;
        let s = t.elapsed().as_secs_f64();
        let bytes = key.size_bytes() as u64;
        seconds += s;
        expanded += bytes;
        rows.push(json!({
            "tag": tag, "seconds": s, "stored_bytes": file.stored_bytes(tag),
            "expanded_bytes": bytes, "max_level": key.max_level(),
        }));
    }
    let v = json!({
        "open_seconds": open_seconds,
        "keys": rows,
        "expanded_bytes_per_second": expanded as f64 / seconds,
    });
    println!("{}", serde_json::to_string_pretty(&v)?);
    Ok(())
}
