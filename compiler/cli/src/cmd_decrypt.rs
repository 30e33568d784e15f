//! `fhec decrypt PLAN --secret-key DIR/secret.key --input OUT.ct -o OUT.npy`: the client reads the
//! plan's outputs out of the server's ciphertexts with its secret key.

use std::path::PathBuf;

use fhec_ir::npy::to_npy_f32;
use fhec_ir::Tensor;
use fhec_runtime::exec::files::{ciphertexts_from_bytes_in, secret_key_from_bytes, FileKind};
use fhec_runtime::exec::PlanDecryptor;

use crate::encrypted_infer::{exec_err, write_atomic, BoundPlan};
use crate::error::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The plan written by `fhec compile`.
    plan: PathBuf,
    /// The secret key from `fhec keygen`.
    #[arg(long)]
    secret_key: PathBuf,
    /// The encrypted outputs from `fhec run`.
    #[arg(long)]
    input: PathBuf,
    /// Where to write the outputs (.npy, float32): the plan's output tensor with its shape, or all
    /// outputs flattened and concatenated when there are several.
    #[arg(short = 'o', long = "output")]
    output: PathBuf,
    /// Accept the plan's TEST_INSECURE_* parameters (tests only).
    #[arg(long)]
    allow_insecure: bool,
}

pub fn run(args: Args) -> Result<(), CliError> {
    let bound = BoundPlan::load(&args.plan, args.allow_insecure)?;
    let (keyset, secret) = bound.read(&args.secret_key, "secret key", secret_key_from_bytes)?;
    let (found, cts) = bound.read(
        &args.input,
        "encrypted outputs",
        |plan, params, bytes, file| {
            ciphertexts_from_bytes_in(FileKind::OutputCiphertexts, plan, params, bytes, file)
        },
    )?;
    let input_file = args.input.display().to_string();
    keyset
        .check(&args.secret_key.display().to_string(), found, &input_file)
        .map_err(exec_err)?;
    let BoundPlan { plan, params } = bound;
    let decryptor = PlanDecryptor::new(&params, secret).map_err(exec_err)?;
    let mut values = Vec::new();
    for (sig, cts) in plan.outputs.iter().zip(&cts) {
        values.push(decryptor.decrypt_tensor(sig, cts).map_err(exec_err)?);
    }
    let tensor = match (plan.outputs.as_slice(), values.as_slice()) {
        ([sig], [v]) => Tensor::new(sig.shape.clone(), v.clone()),
        _ => {
            let flat = values.concat();
            Tensor::new(vec![flat.len()], flat)
        }
    }
    .map_err(|e| CliError::ir(&input_file, e))?;
    write_atomic(&args.output, &to_npy_f32(&tensor))?;
    let shown: Vec<String> = tensor
        .data
        .iter()
        .take(16)
        .map(|v| format!("{v:.6}"))
        .collect();
    println!(
        "decrypted {} value(s) into {}: [{}{}]",
        tensor.data.len(),
        args.output.display(),
        shown.join(", "),
        if tensor.data.len() > 16 { ", ..." } else { "" }
    );
    Ok(())
}
