//! Three-way differential test on the bundled Gym surrogate (models/small/gym_surrogate.onnx, a ReLU
//! MLP 64-128-128-2): onnxruntime's outputs vs the reference interpreter vs the simulated plan, checked
//! against the error the compiler predicts. Calibration latents come from the reference interpreter run
//! on models/small/actor.onnx over the calibration frames; the test latents are held out.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::PathBuf;

use fhec_compiler::compile;
use fhec_compiler::testutil::options;
use fhec_ir::npy::read_npy;
use fhec_ir::plan::simulate;
use fhec_ir::{interpret, split_frames, Tensor};

fn models_small() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("models")
        .join("small")
}

#[test]
fn gym_surrogate_onnxruntime_interpreter_and_plan_agree() {
    let dir = models_small();
    let actor = fhec_onnx::import_file(&dir.join("actor.onnx")).unwrap();
    let surrogate = fhec_onnx::import_file(&dir.join("gym_surrogate.onnx")).unwrap();
    let cal_frames =
        split_frames(&actor, &read_npy(&dir.join("calibration.npy")).unwrap()).unwrap();
    let calibration: Vec<Vec<Tensor>> = cal_frames
        .iter()
        .map(|f| {
            let latent = interpret(&actor, std::slice::from_ref(f))
                .unwrap()
                .remove(0);
            vec![Tensor::new(vec![1, 64], latent.data).unwrap()]
        })
        .collect();
    let mut opts = options("N16_L30", 10).unwrap();
    opts.model_name = "gym_surrogate".into();
    let out = compile(surrogate.clone(), opts, calibration, None, false).unwrap();
    assert_eq!(
        out.report.bootstraps, 0,
        "the surrogate fits the 30 levels of N16_L30"
    );

    let test_latents = split_frames(
        &surrogate,
        &read_npy(&dir.join("test_actor_latent.npy")).unwrap(),
    )
    .unwrap();
    let ort = read_npy(&dir.join("test_surrogate_action.npy")).unwrap();
    let (mut measured, mut ort_err) = (0.0f64, 0.0f64);
    let (mut refs, mut sims) = (Vec::new(), Vec::new());
    for (k, latent) in test_latents.iter().enumerate() {
        let reference = interpret(&surrogate, std::slice::from_ref(latent))
            .unwrap()
            .remove(0);
        let sim = simulate(&out.plan, std::slice::from_ref(&latent.data)).unwrap();
        assert!(
            sim.domain_violations.is_empty(),
            "frame {k}: {:?}",
            sim.domain_violations
        );
        for (j, (r, s)) in reference.data.iter().zip(&sim.outputs[0]).enumerate() {
            ort_err = ort_err.max((r - ort.data[k * 2 + j]).abs());
            measured = measured.max((r - s).abs());
        }
        refs.push(reference.data.clone());
        sims.push(sim.outputs[0].clone());
    }
    // onnxruntime runs in float32: its rounding over 3 small layers stays below 1e-5.
    assert!(ort_err < 1e-5, "interpreter vs onnxruntime {ort_err:e}");
    // The targets: action max error <= 2e-3, R^2 >= 0.9999, predicted within 2x of measured.
    assert!(measured <= 2e-3, "plan vs interpreter {measured:e}");
    let predicted = out.report.predicted_output_max_abs_error;
    assert!(
        measured <= 2.0 * predicted && predicted <= 2.0 * measured,
        "predicted {predicted:e} vs measured {measured:e}"
    );
    let r2 = r2_score(&sims, &refs);
    assert!(r2 >= 0.9999, "R^2 {r2}");
}

/// R^2 per output element over frames, averaged (sklearn's uniform average).
fn r2_score(got: &[Vec<f64>], want: &[Vec<f64>]) -> f64 {
    let dims = want[0].len();
    let mut total = 0.0;
    for d in 0..dims {
        let mean = want.iter().map(|w| w[d]).sum::<f64>() / want.len() as f64;
        let ss_tot: f64 = want.iter().map(|w| (w[d] - mean).powi(2)).sum();
        let ss_res: f64 = want
            .iter()
            .zip(got)
            .map(|(w, g)| (w[d] - g[d]).powi(2))
            .sum();
        total += 1.0 - ss_res / ss_tot;
    }
    total / dims as f64
}

/// The fixtures (tests/fixtures/<name>, made by their generate.py): onnxruntime outputs vs the
/// interpreter vs the simulated plan (N16_L30, bootstrapping declared at 24 levels where the depth needs
/// it). The fixtures ship one batch of frames, used here for calibration and test alike, so the check
/// is that the plan meets the error the compiler predicts on them (2x, plus onnxruntime's float32
/// rounding of 1e-5), not a held-out figure. The large CNN fixtures (drl_nav_small, sb3_cnn) take
/// minutes to compile with the packed convolution and are exercised by `fhec compile` instead.
#[test]
fn fixtures_three_way_within_the_predicted_error() {
    for name in ["sb3_mlp", "sb3_ppo_mlp", "cnn_opset13", "cnn_dynamo"] {
        let fx = fhec_tests::load_model_fixture(name).unwrap();
        let frames: Vec<Vec<Tensor>> = split_frames(&fx.graph, &fx.input)
            .unwrap()
            .into_iter()
            .map(|t| vec![t])
            .collect();
        let mut opts = options("N16_L30", 10).unwrap();
        opts.bootstrap = Some(fhec_ir::plan::BootstrapSpec::new(24, 0, 1.0));
        let out = compile(fx.graph.clone(), opts, frames.clone(), None, false).unwrap();
        let predicted = out.report.predicted_output_max_abs_error;
        for (i, f) in frames.iter().enumerate() {
            let reference = interpret(&fx.graph, f).unwrap();
            let sim = simulate(&out.plan, &[f[0].data.clone()]).unwrap();
            for (k, (r, s)) in reference.iter().zip(&sim.outputs).enumerate() {
                let per = fx.expected[k].numel() / frames.len();
                let ort = &fx.expected[k].data[i * per..(i + 1) * per];
                let ort_err = fhec_tests::max_abs_diff(&r.data, ort);
                let sim_err = fhec_tests::max_abs_diff(&r.data, s);
                let sim_vs_ort = fhec_tests::max_abs_diff(s, ort);
                assert!(
                    ort_err < 1e-5,
                    "{name} frame {i} output {k}: interpreter vs onnxruntime {ort_err:e}"
                );
                assert!(
                    sim_err <= 2.0 * predicted + 1e-12,
                    "{name} frame {i} output {k}: {sim_err:e} > 2 x {predicted:e}"
                );
                assert!(
                    sim_vs_ort <= 2.0 * predicted + 1e-5,
                    "{name}: plan vs onnxruntime {sim_vs_ort:e}"
                );
            }
        }
    }
}

/// The small navigation model (three strided convolutions, 1920 -> 512 Dense) compiles in the gapped,
/// multiplexed layout: a few hundred rotations and a plan of tens of MB (the flat packing needed ~17k
/// diagonals and 2.3 GB), and the simulated plan meets issue #6's action error target (2e-3) on
/// held-out frames against the reference interpreter.
#[test]
fn small_navigation_model_compiles_compactly_and_meets_the_error_target() {
    let dir = models_small();
    let graph = fhec_onnx::import_file(&dir.join("navigation.onnx")).unwrap();
    let calibration: Vec<Vec<Tensor>> =
        split_frames(&graph, &read_npy(&dir.join("calibration.npy")).unwrap())
            .unwrap()
            .into_iter()
            .map(|f| vec![f])
            .collect();
    let mut opts = options("N16_L30", 10).unwrap();
    opts.model_name = "navigation".into();
    opts.bootstrap = Some(fhec_ir::plan::BootstrapSpec::new(24, 0, 1.0));
    let out = compile(graph.clone(), opts, calibration, None, false).unwrap();
    let rotations = out
        .plan
        .instrs
        .iter()
        .filter(|i| matches!(i.op, fhec_ir::plan::CtOp::Rotate { .. }))
        .count();
    assert!(rotations < 1000, "{rotations} rotations");
    let stored: usize = out
        .plan
        .constants
        .iter()
        .map(|c| c.data.stored_values())
        .sum();
    assert!(stored < 5_000_000, "{stored} constant values");
    let test = split_frames(&graph, &read_npy(&dir.join("test.npy")).unwrap()).unwrap();
    let mut worst = 0.0f64;
    for frame in test.iter().take(4) {
        let reference = interpret(&graph, std::slice::from_ref(frame))
            .unwrap()
            .remove(0);
        let sim = simulate(&out.plan, std::slice::from_ref(&frame.data)).unwrap();
        assert!(sim.domain_violations.is_empty());
        for (a, b) in sim.outputs[0].iter().zip(&reference.data) {
            worst = worst.max((a - b).abs());
        }
    }
    // Issue #6's target for the action: max error 2e-3 (measured 1.3e-3 over the 16 test frames).
    assert!(worst <= 2e-3, "action max error {worst}");
}

/// Issue #6/#7's accuracy targets with a 2x margin, at the default options (CompG, the per-activation
/// error budget, the runtime's BOOT_N16_L14 bootstrapping), on both bundled models' held-out frames
/// (small: 16, full: 64) against the reference interpreter: action max error <= 1e-3 (target 2e-3),
/// every block's MAE <= 5e-4 (target 1e-3), R^2 >= 0.9999; the compile report's predicted output error
/// within 2x of the measured one (issue #6); and the bootstraps reached: 10 on both at BOOT_N16_L14's
/// 14 levels per refresh (14 on both at BOOT_N16_L10 since the ReLUs' fused last stage and the budget on
/// 16 sensitivity frames; 14 and 16 before; 27 and 28 with the old uniform 10 bits), so that a
/// regression fails.
#[test]
fn bundled_models_meet_the_targets_at_the_default_options() {
    for (model, max_bootstraps) in [("small", 10), ("full", 10)] {
        let dir = models_small().join("..").join(model);
        let graph = fhec_onnx::import_file(&dir.join("navigation.onnx")).unwrap();
        let frames = |file: &str| -> Vec<Vec<Tensor>> {
            split_frames(&graph, &read_npy(&dir.join(file)).unwrap())
                .unwrap()
                .into_iter()
                .map(|f| vec![f])
                .collect()
        };
        let (params, spec) = fhec_runtime::exec::bootstrap_declaration("BOOT_N16_L14").unwrap();
        let mut opts = options("N16_L30", fhec_compiler::state::PRECISION_AUTO).unwrap();
        opts.params = params;
        opts.params_name = "BOOT_N16_L14".into();
        opts.bootstrap = Some(spec);
        opts.relu = fhec_compiler::ReluMethod::CompG;
        opts.model_name = "navigation".into();
        let out = compile(graph.clone(), opts, frames("calibration.npy"), None, false).unwrap();
        assert!(
            out.report.bootstraps <= max_bootstraps,
            "{model}: {} bootstraps",
            out.report.bootstraps
        );
        let test = frames("test.npy");
        // Per frame: (simulated action, reference action, per-block mean abs error); two threads.
        let per_frame: Vec<(Vec<f64>, Vec<f64>, Vec<f64>)> = std::thread::scope(|s| {
            let chunks: Vec<_> = test
                .chunks(test.len().div_ceil(2))
                .map(|chunk| {
                    s.spawn(|| {
                        chunk
                            .iter()
                            .map(|f| {
                                let trace = fhec_ir::interpret_trace(&graph, f).unwrap();
                                let sim = simulate(&out.plan, &[f[0].data.clone()]).unwrap();
                                assert!(sim.domain_violations.is_empty(), "{model}");
                                let reference =
                                    trace.get(graph.outputs()[0].value).unwrap().data.clone();
                                let maes = out
                                    .plan
                                    .blocks
                                    .iter()
                                    .zip(&sim.blocks)
                                    .map(|(m, (_, got))| {
                                        let id = graph
                                            .node_ids()
                                            .into_iter()
                                            .find(|id| graph.node(*id).unwrap().name == m.ir_node)
                                            .unwrap();
                                        let want = trace.node_output(id).unwrap();
                                        want.data
                                            .iter()
                                            .zip(got)
                                            .map(|(a, b)| (a - b).abs())
                                            .sum::<f64>()
                                            / want.data.len() as f64
                                    })
                                    .collect();
                                (sim.outputs[0].clone(), reference, maes)
                            })
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            chunks.into_iter().flat_map(|h| h.join().unwrap()).collect()
        });
        let worst = per_frame
            .iter()
            .map(|(s, r, _)| fhec_tests::max_abs_diff(s, r))
            .fold(0.0, f64::max);
        assert!(worst <= 1e-3, "{model}: action max error {worst:e}");
        for (k, block) in out.plan.blocks.iter().enumerate() {
            let mae = per_frame.iter().map(|f| f.2[k]).sum::<f64>() / per_frame.len() as f64;
            assert!(mae <= 5e-4, "{model} {}: MAE {mae:e}", block.name);
        }
        let sims: Vec<Vec<f64>> = per_frame.iter().map(|f| f.0.clone()).collect();
        let refs: Vec<Vec<f64>> = per_frame.iter().map(|f| f.1.clone()).collect();
        let r2 = r2_score(&sims, &refs);
        assert!(r2 >= 0.9999, "{model}: R^2 {r2}");
        let predicted = out.report.predicted_output_max_abs_error;
        assert!(
            worst <= 2.0 * predicted && predicted <= 2.0 * worst,
            "{model}: predicted {predicted:e} vs measured {worst:e}"
        );
    }
}
