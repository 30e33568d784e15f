//! `fhec encrypt PLAN --public-key DIR/public.key --input FRAMES.npy -o IN.ct`: packs one frame into
//! slots per the plan's input layout and encrypts it with the public key.

use std::path::PathBuf;

use fhec_runtime::exec::encrypt_inputs;
use fhec_runtime::exec::files::{
    ciphertexts_to_bytes_in, public_key_from_bytes, FileKind, KeySetId,
};

use crate::encrypted_infer::{exec_err, plan_frames, write_atomic, BoundPlan};
use crate::error::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The plan written by `fhec compile`.
    plan: PathBuf,
    /// The public key from `fhec keygen`.
    #[arg(long)]
    public_key: PathBuf,
    /// Frames (.npy): one frame of the plan's input shape, or a batch [B, ...].
    #[arg(long)]
    input: PathBuf,
    /// Which frame of a batch to encrypt.
    #[arg(long, default_value_t = 0)]
    frame: usize,
    /// Where to write the ciphertexts.
    #[arg(short = 'o', long = "output")]
    output: PathBuf,
    /// Accept the plan's TEST_INSECURE_* parameters (tests only).
    #[arg(long)]
    allow_insecure: bool,
}

pub fn run(args: Args) -> Result<(), CliError> {
    let bound = BoundPlan::load(&args.plan, args.allow_insecure)?;
    let public = bound.read(&args.public_key, "public key", public_key_from_bytes)?;
    let BoundPlan { plan, params } = bound;
    let data = fhec_ir::npy::read_npy(&args.input).map_err(CliError::Npy)?;
    let frames = plan_frames(&plan, &data, &args.input.display().to_string())?;
    let frame = frames.get(args.frame).ok_or_else(|| {
        CliError::Usage(format!(
            "--frame {}: {} holds {} frame(s)",
            args.frame,
            args.input.display(),
            frames.len()
        ))
    })?;
    let cts =
        encrypt_inputs(&plan, &params, &public, std::slice::from_ref(frame)).map_err(exec_err)?;
    let bytes = ciphertexts_to_bytes_in(
        FileKind::InputCiphertexts,
        &plan,
        KeySetId::of(&public),
        &cts,
    );
    write_atomic(&args.output, &bytes)?;
    println!(
        "frame {} of {} encrypted into {} ciphertext(s), {} bytes: {}",
        args.frame,
        args.input.display(),
        cts.iter().map(Vec::len).sum::<usize>(),
        bytes.len(),
        args.output.display()
    );
    Ok(())
}
