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
    /// CKKS parameter preset, without bootstrapping (unless --bootstrap-level declares it). Default
    /// (neither --params nor --bootstrap-preset): N16_L30 when the circuit fits its 30 levels, else the
    /// bootstrapping preset BOOT_N16_L14, the same choice as `fhec infer MODEL.onnx`.
    #[arg(long)]
    pub params: Option<String>,
    /// Accept a TEST_INSECURE_* preset (tests only).
    #[arg(long)]
    pub allow_insecure: bool,
    /// Declare that the parameters provide bootstrapping, refreshing ciphertexts to this level.
    #[arg(long, conflicts_with = "bootstrap_preset")]
    pub bootstrap_level: Option<u32>,
    /// Compile for a bootstrapping preset (BOOT_N16_L14, BOOT_N16_L10, TEST_INSECURE_BOOT_N11, ...):
    /// its parameters replace --params and the plan bootstraps with the runtime's circuit (`fhec run`
    /// executes it).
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

/// The parameters `fhec compile` targets without `--params` or `--bootstrap-preset` when the circuit
/// fits its levels (no bootstrapping: fastest), and [`DEFAULT_BOOTSTRAP_PRESET`] otherwise. The same
/// pair as `fhec infer MODEL.onnx`, so both give the same plan and fingerprint.
pub const DEFAULT_PRESET: &str = "N16_L30";

/// The bootstrapping preset of the default (128-bit secure, docs/bootstrapping.md).
pub const DEFAULT_BOOTSTRAP_PRESET: &str = "BOOT_N16_L14";

/// What one compilation targets: a parameter preset and, for a bootstrapping preset, its name and the
/// runtime circuit's declaration.
#[derive(Clone, Debug)]
struct Target {
    params_name: String,
    params: CkksParamsLiteral,
    bootstrap: Option<BootstrapSpec>,
    /// The runtime's bootstrapping preset the plan is for (its circuit's keys join the report).
    bootstrap_preset: Option<String>,
}

impl Target {
    fn preset(name: &str) -> Result<Self, CompileCmdError> {
        Ok(Self {
            params_name: name.to_string(),
            params: CkksParamsLiteral::preset(name)
                .map_err(|e| CompileCmdError::Params(e.to_string()))?,
            bootstrap: None,
            bootstrap_preset: None,
        })
    }

    fn bootstrap_preset(name: &str) -> Result<Self, CompileCmdError> {
        let (params, spec) = fhec_runtime::exec::bootstrap_declaration(name)
            .map_err(|e| CompileCmdError::Params(e.to_string()))?;
        Ok(Self {
            params_name: name.to_string(),
            params,
            bootstrap: Some(spec),
            bootstrap_preset: Some(name.to_string()),
        })
    }
}

/// Why the default chose its preset (one line of the report).
fn default_choice_note(depth: Option<u32>, chosen: &str, levels: u32) -> String {
    let depth = depth.map_or_else(|| "?".to_string(), |d| d.to_string());
    if chosen == DEFAULT_PRESET {
        format!(
            "parameters: {DEFAULT_PRESET} (default: the circuit needs {depth} levels of its {levels}, no bootstrapping)"
        )
    } else {
        format!(
            "parameters: {chosen} (default: the circuit needs {depth} levels, more than {DEFAULT_PRESET}'s {levels}; give --params {DEFAULT_PRESET} to refuse instead)"
        )
    }
}

/// Counts a bootstrapping plan's keys in the report as the runtime makes and holds them: every
/// circuit the plan bootstraps with (one per slot count; `full` is the preset's full-slot one, built
/// beside the compile), merged as keygen merges them, and in the predicted peak the keys a server on
/// its key file holds at once (`exec::key_memory`: one circuit phase's keys, plus the widest window
/// under `fhec run`'s and `infer`'s default `--key-window-mib`, `exec::key_window_loads`).
fn count_server_keys(
    out: &mut fhec_compiler::CompileOutput,
    full: fhec_runtime::bootstrap::BootstrapCircuit,
) -> Result<(), CompileCmdError> {
    let params = full.params().clone();
    let runtime = |e: fhec_runtime::exec::ExecError| CompileCmdError::Params(e.to_string());
    let Some(set) = fhec_runtime::exec::bootstraps::PlanBootstraps::with_prebuilt(
        &out.plan,
        &params,
        vec![full],
    )
    .map_err(runtime)?
    else {
        return Ok(());
    };
    let circuits = fhec_runtime::exec::plan_circuit_key_levels(&set);
    out.report
        .count_bootstrap_keys(&out.plan, &crate::encrypted_infer::cost_keys(&circuits));
    let held = fhec_runtime::exec::key_memory_with(&out.plan, &params, Some(set.clone()))
        .map_err(runtime)?;
    let window = fhec_runtime::exec::key_window_loads_with(
        &out.plan,
        &params,
        Some(set),
        crate::encrypted_infer::mib(Some(crate::encrypted_infer::DEFAULT_KEY_WINDOW_MIB)),
    )
    .map_err(runtime)?;
    out.report
        .count_server_keys(held.resident_bytes + window.peak_bytes);
    Ok(())
}

pub fn run(args: &CompileArgs) -> Result<(), CompileCmdError> {
    let start = Instant::now();
    let model_bytes = std::fs::read(&args.model).map_err(|source| CompileCmdError::Io {
        what: "reading the model",
        path: args.model.display().to_string(),
        source,
    })?;
    let graph = import_model(&args.model)?;
    // Neither --params, --bootstrap-preset nor --bootstrap-level: compile for the bootstrapping preset,
    // and recompile for DEFAULT_PRESET when the circuit turns out to fit its levels.
    let default_choice =
        args.params.is_none() && args.bootstrap_preset.is_none() && args.bootstrap_level.is_none();
    let mut target = match (&args.bootstrap_preset, &args.params) {
        (Some(name), _) => Target::bootstrap_preset(name)?,
        (None, Some(name)) => Target::preset(name)?,
        (None, None) if default_choice => Target::bootstrap_preset(DEFAULT_BOOTSTRAP_PRESET)?,
        (None, None) => Target::preset(DEFAULT_PRESET)?,
    };
    let allow = if args.allow_insecure {
        AllowInsecure::YesForTestsOnly
    } else {
        AllowInsecure::No
    };
    target.params.check(allow).map_err(|e| {
        CompileCmdError::Params(format!(
            "{e} (preset {}; test-only presets need --allow-insecure)",
            target.params_name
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
    let max_level = target.params.log_q.len().saturating_sub(1) as u32;
    match args.bootstrap_level {
        Some(l) if l == 0 || l > max_level => {
            return Err(CompileCmdError::Option {
                option: "bootstrap-level",
                value: l.to_string(),
                message: format!("must be in 1..={max_level}"),
            })
        }
        Some(l) => target.bootstrap = Some(BootstrapSpec::new(l, 0, 1.0)),
        None => {}
    }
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
    let model_name = args
        .model
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let options_for = |target: &Target| CompileOptions {
        params_name: target.params_name.clone(),
        params: target.params.clone(),
        bootstrap: target.bootstrap.clone(),
        precision_bits: args
            .precision
            .unwrap_or(fhec_compiler::state::PRECISION_AUTO),
        conv,
        relu,
        range_margin: args.range_margin,
        model_name: model_name.clone(),
        fingerprint: fingerprint(
            &model_bytes,
            &format!(
                "{} {} {} {} {:?} {}",
                target.params_name,
                args.conv,
                precision_text,
                args.relu,
                args.bootstrap_level,
                args.range_margin
            ),
        ),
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
                options_for(&target),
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
    // The bootstrapping circuits' keys belong in the report's key count; building the full circuit
    // takes about 1.5 s at 2^16, so it runs beside the compile.
    let full_circuit = target
        .bootstrap_preset
        .clone()
        .map(|name| std::thread::spawn(move || fhec_runtime::exec::bootstrap_circuit(&name)));
    let mut out = compile(
        graph.clone(),
        options_for(&target),
        calibration.clone(),
        pass_refs.as_deref(),
        args.print_ir_after_all,
    )?;
    let mut choice_note = None;
    if default_choice {
        let shallow = Target::preset(DEFAULT_PRESET)?;
        let levels = shallow.params.log_q.len().saturating_sub(1) as u32;
        let depth = out.state.depth_needed;
        if depth.is_some_and(|d| d <= levels) {
            // The lowering does not depend on the modulus chain (same ring degree), so the depth is
            // the one the shallow preset's compile would count.
            out = compile(
                graph,
                options_for(&shallow),
                calibration,
                pass_refs.as_deref(),
                args.print_ir_after_all,
            )?;
            target = shallow;
        }
        choice_note = Some(default_choice_note(depth, &target.params_name, levels));
    }
    if let (Some(handle), Some(_)) = (full_circuit, &target.bootstrap_preset) {
        let built = handle
            .join()
            .map_err(|_| {
                CompileCmdError::Params("building the bootstrapping circuit failed".into())
            })?
            .map_err(|e| CompileCmdError::Params(e.to_string()))?;
        count_server_keys(&mut out, built)?;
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
            if let Some(note) = &choice_note {
                obj.insert(
                    "params_choice".into(),
                    serde_json::Value::String(note.clone()),
                );
            }
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        if let Some(note) = &choice_note {
            println!("{note}");
        }
        print!("{}", out.report.to_text());
        println!(
            "plan written to {} ({} bytes) in {seconds:.2} s",
            path.display(),
            bytes.len()
        );
    }
    Ok(())
}
