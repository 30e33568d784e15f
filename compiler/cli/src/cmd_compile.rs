//! `fhec compile MODEL.onnx`: compiles a model into a ciphertext-op plan and prints the report.

use std::path::{Path, PathBuf};
use std::time::Instant;

use fhec_compiler::{compile, fingerprint, run_pipeline, CompileOptions, ConvStrategy, ReluMethod};
use fhec_ir::ckks_params::{AllowInsecure, CkksParamsLiteral};
use fhec_ir::plan::{binary, BootstrapSpec, Plan};
use fhec_ir::Tensor;

/// Errors of `fhec compile` and `fhec simulate`.
#[derive(Debug, thiserror::Error)]
pub enum CompileCmdError {
    #[error("{0}")]
    Compile(#[from] fhec_compiler::CompileError),
    #[error("{0}")]
    Ir(#[from] fhec_ir::IrError),
    #[error("{0}")]
    Plan(#[from] fhec_ir::plan::PlanError),
    #[error("reading the model {path}: {message}")]
    Model { path: String, message: String },
    #[error("{what} {path}: {source}")]
    Io {
        what: &'static str,
        path: String,
        source: std::io::Error,
    },
    #[error("{0}")]
    Params(String),
    #[error("invalid option --{option} {value}: {message}")]
    Option {
        option: &'static str,
        value: String,
        message: String,
    },
    #[error("serialising the report: {0}")]
    Json(#[from] serde_json::Error),
}

impl CompileCmdError {
    /// The CLI's error: a failed write of the result exits 1, everything else is bad input (exit 2).
    pub fn into_cli(self) -> crate::error::CliError {
        match self {
            CompileCmdError::Io {
                what: "writing" | "renaming into",
                source,
                ..
            } => crate::error::CliError::Output(source),
            other => crate::error::CliError::Usage(other.to_string()),
        }
    }
}

#[derive(clap::Args, Debug, Clone)]
pub struct CompileArgs {
    /// The ONNX model.
    pub model: PathBuf,
    /// Where to write the plan (binary; `.json` for JSON). Default: MODEL with extension `.fhecplan`.
    #[arg(short = 'o', long = "output")]
    pub output: Option<PathBuf>,
    /// Calibration frames (.npy, [batch, ...input shape]). Default: calibration.npy next to the model.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Convolution lowering: hft, packed or auto.
    #[arg(long, default_value = "auto")]
    pub conv: String,
    /// One precision for every approximation, in bits (CompG alpha, Tanh error 2^-BITS). Default: each
    /// activation gets an absolute error target instead (ReLU 2e-3 on its calibrated bound, Tanh and
    /// Sigmoid 5e-5; docs/compiler.md, "Error budget").
    #[arg(long)]
    pub precision: Option<u32>,
    /// ReLU approximation: compg (Cheon et al.'s composite comparison, the paper's method) or minimax
    /// (composite minimax sign: shallower, more bootstraps on the bundled models; docs/compiler.md).
    #[arg(long, default_value = "compg")]
    pub relu: String,
    /// CKKS parameter preset.
    #[arg(long, default_value = "N16_L30")]
    pub params: String,
    /// Accept a TEST_INSECURE_* preset (tests only).
    #[arg(long)]
    pub allow_insecure: bool,
    /// Declare that the parameters provide bootstrapping, refreshing ciphertexts to this level.
    #[arg(long, conflicts_with = "bootstrap_preset")]
    pub bootstrap_level: Option<u32>,
    /// Compile for a bootstrapping preset (BOOT_N16_L10, TEST_INSECURE_BOOT_N11, ...): its parameters
    /// replace --params and the plan bootstraps with the runtime's circuit (`fhec run` executes it).
    #[arg(long, conflicts_with = "params")]
    pub bootstrap_preset: Option<String>,
    /// Widen calibrated ranges by this factor before fitting approximations.
    #[arg(long, default_value_t = 1.25)]
    pub range_margin: f64,
    /// Run only these passes (comma-separated), in this order.
    #[arg(long)]
    pub passes: Option<String>,
    /// Print the IR (or plan) after every pass to stderr.
    #[arg(long)]
    pub print_ir_after_all: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Reads frames for the model's input from an .npy batch.
pub fn read_frames(
    graph: &fhec_ir::Graph,
    path: &Path,
) -> Result<Vec<Vec<Tensor>>, CompileCmdError> {
    let batch = fhec_ir::npy::read_npy(path)?;
    Ok(fhec_ir::split_frames(graph, &batch)?
        .into_iter()
        .map(|t| vec![t])
        .collect())
}

pub fn import_model(path: &Path) -> Result<fhec_ir::Graph, CompileCmdError> {
    fhec_onnx::import_file(path).map_err(|e| CompileCmdError::Model {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CompileCmdError> {
    let tmp = fhec_runtime::exec::files::temporary_path(path);
    let io = |what, source| CompileCmdError::Io {
        what,
        path: path.display().to_string(),
        source,
    };
    std::fs::write(&tmp, bytes).map_err(|e| io("writing", e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io("renaming into", e)
    })
}

/// Reads a plan in either format.
pub fn read_plan(path: &Path) -> Result<Plan, CompileCmdError> {
    let bytes = std::fs::read(path).map_err(|source| CompileCmdError::Io {
        what: "reading the plan",
        path: path.display().to_string(),
        source,
    })?;
    Ok(binary::read_any(&bytes)?)
}

pub fn run(args: &CompileArgs) -> Result<(), CompileCmdError> {
    let start = Instant::now();
    let model_bytes = std::fs::read(&args.model).map_err(|source| CompileCmdError::Io {
        what: "reading the model",
        path: args.model.display().to_string(),
        source,
    })?;
    let graph = import_model(&args.model)?;
    let (params_name, params, preset_bootstrap) = match &args.bootstrap_preset {
        Some(name) => {
            let (literal, spec) = fhec_runtime::exec::bootstrap_declaration(name)
                .map_err(|e| CompileCmdError::Params(e.to_string()))?;
            (name.clone(), literal, Some(spec))
        }
        None => (
            args.params.clone(),
            CkksParamsLiteral::preset(&args.params)
                .map_err(|e| CompileCmdError::Params(e.to_string()))?,
            None,
        ),
    };
    let allow = if args.allow_insecure {
        AllowInsecure::YesForTestsOnly
    } else {
        AllowInsecure::No
    };
    params.check(allow).map_err(|e| {
        CompileCmdError::Params(format!(
            "{e} (preset {params_name}; test-only presets need --allow-insecure)"
        ))
    })?;
    let conv = ConvStrategy::parse(&args.conv).ok_or_else(|| CompileCmdError::Option {
        option: "conv",
        value: args.conv.clone(),
        message: "use hft, packed or auto".into(),
    })?;
    let relu = ReluMethod::parse(&args.relu).ok_or_else(|| CompileCmdError::Option {
        option: "relu",
        value: args.relu.clone(),
        message: "use minimax or compg".into(),
    })?;
    let max_level = params.log_q.len().saturating_sub(1) as u32;
    let bootstrap = match args.bootstrap_level {
        Some(l) if l == 0 || l > max_level => {
            return Err(CompileCmdError::Option {
                option: "bootstrap-level",
                value: l.to_string(),
                message: format!("must be in 1..={max_level}"),
            })
        }
        Some(l) => Some(BootstrapSpec {
            output_level: l,
            min_input_level: 0,
            max_abs_input: 1.0,
        }),
        None => preset_bootstrap,
    };
    let cal_path = match &args.calibration {
        Some(p) => p.clone(),
        None => {
            let p = args
                .model
                .parent()
                .unwrap_or(Path::new("."))
                .join("calibration.npy");
            if !p.exists() {
                return Err(fhec_compiler::CompileError::NoCalibration.into());
            }
            p
        }
    };
    if args.precision == Some(fhec_compiler::state::PRECISION_AUTO) {
        return Err(CompileCmdError::Option {
            option: "precision",
            value: "0".into(),
            message:
                "give at least 1 bit, or leave --precision out for the per-activation error budget"
                    .into(),
        });
    }
    let calibration = read_frames(&graph, &cal_path)?;
    let precision_text = args
        .precision
        .map_or_else(|| "auto".to_string(), |p| p.to_string());
    let options_text = format!(
        "{} {} {} {} {:?} {}",
        params_name, args.conv, precision_text, args.relu, args.bootstrap_level, args.range_margin
    );
    let model_name = args
        .model
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let options = CompileOptions {
        params_name,
        params,
        bootstrap,
        precision_bits: args
            .precision
            .unwrap_or(fhec_compiler::state::PRECISION_AUTO),
        conv,
        relu,
        range_margin: args.range_margin,
        model_name,
        fingerprint: fingerprint(&model_bytes, &options_text),
        source_model: Some(args.model.display().to_string()),
    };
    let pass_list: Option<Vec<String>> = args.passes.as_ref().map(|p| {
        p.split(',')
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty())
            .collect()
    });
    let pass_refs: Option<Vec<&str>> = pass_list
        .as_ref()
        .map(|v| v.iter().map(String::as_str).collect());
    // A pass list that stops before the plan is managed prints the state it reached and writes nothing.
    if let Some(list) = &pass_refs {
        if !list.contains(&"manage-scales") {
            let (state, printed) = run_pipeline(
                graph,
                options,
                calibration,
                Some(list),
                args.print_ir_after_all,
            )?;
            for (name, text) in &printed {
                eprintln!("// ----- after {name} -----\n{text}");
            }
            print!("{}", fhec_compiler::pass::print_state(&state)?);
            return Ok(());
        }
    }
    // The bootstrapping circuit's rotation keys belong in the report's key count; building the circuit
    // takes about 1.5 s at 2^16, so it runs beside the compile.
    let boot_rotations = args
        .bootstrap_preset
        .clone()
        .map(|name| std::thread::spawn(move || fhec_runtime::exec::bootstrap_rotations(&name)));
    let mut out = compile(
        graph,
        options,
        calibration,
        pass_refs.as_deref(),
        args.print_ir_after_all,
    )?;
    if let Some(handle) = boot_rotations {
        let rotations = handle
            .join()
            .map_err(|_| {
                CompileCmdError::Params("building the bootstrapping circuit failed".into())
            })?
            .map_err(|e| CompileCmdError::Params(e.to_string()))?;
        let bootstraps = out
            .plan
            .instrs
            .iter()
            .any(|i| matches!(i.op, fhec_ir::plan::CtOp::Bootstrap { .. }));
        if bootstraps {
            out.report
                .count_bootstrap_keys(&out.plan, &fhec_compiler::cost::BootstrapKeys { rotations });
        }
    }
    for (name, text) in &out.printed {
        eprintln!("// ----- after {name} -----\n{text}");
    }
    let path = args
        .output
        .clone()
        .unwrap_or_else(|| args.model.with_extension("fhecplan"));
    let bytes = if path.extension().is_some_and(|e| e == "json") {
        out.plan.to_json()?.into_bytes()
    } else {
        binary::to_bytes(&out.plan)?
    };
    write_atomic(&path, &bytes)?;
    let seconds = start.elapsed().as_secs_f64();
    if args.json {
        let mut v = serde_json::to_value(&out.report)?;
        if let Some(obj) = v.as_object_mut() {
            obj.insert(
                "plan".into(),
                serde_json::Value::String(path.display().to_string()),
            );
            obj.insert("plan_bytes".into(), serde_json::Value::from(bytes.len()));
            obj.insert("compile_seconds".into(), serde_json::Value::from(seconds));
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print!("{}", out.report.to_text());
        println!(
            "plan written to {} ({} bytes) in {seconds:.2} s",
            path.display(),
            bytes.len()
        );
    }
    Ok(())
}
