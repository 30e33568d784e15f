//! `fhec keygen PLAN --out DIR`: the client makes its keys for one plan: DIR/secret.key (stays with
//! the client), DIR/public.key (for encrypting) and DIR/eval.keys (for the server), holding only the
//! keys the plan uses (with the bootstrapping keys when it bootstraps). Every file carries the plan's fingerprint.

use std::path::PathBuf;

use fhec_runtime::exec::files::{public_key_to_bytes, secret_key_to_bytes};
use fhec_runtime::exec::{key_counts, key_memory, progress_bar};

use crate::encrypted_infer::{
    check_key_memory, exec_err, write_atomic, write_keys, BoundPlan, KeysReport,
};
use crate::error::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The plan written by `fhec compile`.
    plan: PathBuf,
    /// Directory for secret.key, public.key and eval.keys (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Accept the plan's TEST_INSECURE_* parameters (tests only).
    #[arg(long)]
    allow_insecure: bool,
}

pub fn run(args: Args) -> Result<(), CliError> {
    let BoundPlan { plan, params } = BoundPlan::load(&args.plan, args.allow_insecure)?;
    std::fs::create_dir_all(&args.out).map_err(|e| {
        CliError::Output(std::io::Error::new(
            e.kind(),
            format!("creating {}: {e}", args.out.display()),
        ))
    })?;
    let counts = KeysReport::new(
        &key_counts(&plan, &params).map_err(exec_err)?,
        &key_memory(&plan, &params).map_err(exec_err)?,
    );
    // Keygen itself holds one key at a time; the check is for the server that will run the plan
    // (usually this machine too), so that keys it cannot hold are not made.
    check_key_memory(&counts)?;
    let pb = progress_bar(counts.total, "keygen", false);
    // Each evaluation key is written as it is made, then dropped; a bootstrapping plan's
    // encapsulation keys go into eval.keys too: they are public evaluation material.
    let (keys, keyset, eval_size) = write_keys(&plan, &params, &args.out.join("eval.keys"), &pb)?;
    pb.finish_and_clear();
    let public = public_key_to_bytes(&plan, &keys.public);
    let secret = secret_key_to_bytes(&plan, keyset, &keys.secret);
    write_atomic(&args.out.join("public.key"), &public)?;
    write_atomic(&args.out.join("secret.key"), &secret)?;
    println!(
        "keys for plan {} (fingerprint {}, key set {keyset}) in {}: {counts}; eval.keys {} bytes, public.key {} bytes, secret.key {} bytes (keep it on the client)",
        args.plan.display(),
        plan.model_fingerprint,
        args.out.display(),
        eval_size,
        public.len(),
        secret.len()
    );
    Ok(())
}
