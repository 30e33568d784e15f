//! Bootstrap inputs scaled into the declared range, checked encrypted at TEST_INSECURE_BOOT_N11:
//! a value of magnitude ~30 refreshed at the waterline loses about 117 (2 m Delta / q_0)^4 of itself
//! in EvalMod (the sine's quintic term, t doubled by the real-slot projection); labelled at
//! Delta / B it comes back at the bootstrap's noise. The simulator's EvalMod model predicts the
//! first error, and the decrypted result is compared with it.
//! Release mode only: bootstrapping keys and bootstraps take seconds there and minutes in debug.
#![cfg(not(debug_assertions))]
#![allow(clippy::unwrap_used, clippy::panic, reason = "tests fail by panicking")]

use fhec_compiler::compile;
use fhec_compiler::testutil::{dense, frames, options};
use fhec_ir::ckks_params::AllowInsecure;
use fhec_ir::plan::{simulate, CtOp, Plan};
use fhec_ir::{interpret, Graph};
use fhec_runtime::bootstrap::params::{TEST_INSECURE_BOOT_N11, TEST_INSECURE_BOOT_N11_SINE};
use fhec_runtime::ckks::Parameters;
use fhec_runtime::exec::{
    bootstrap_declaration, encrypt_inputs, generate_keys, ExecOptions, PlanDecryptor, PlanExecutor,
};

/// x[1,8] -> 6 x dense 8 -> dense 4: seven products where the preset has 5 levels below its
/// bootstrap primes, so one dense output (no activation: values of the inputs' order) is refreshed.
fn linear_graph() -> Graph {
    let mut g = Graph::new();
    let mut v = g.add_input("x", vec![1, 8]);
    for layer in 0..6u64 {
        v = dense(&mut g, &format!("fc{layer}"), v, 8, 8, 3 + 2 * layer).unwrap();
    }
    let y = dense(&mut g, "head", v, 8, 4, 31).unwrap();
    g.add_output("y", y).unwrap();
    g
}

/// Input amplitude: every value of the circuit is then of this order.
const AMPLITUDE: f64 = 64.0;

/// The graph compiled for the preset; `declared_range`: the bootstrap's declared |m| bound (a huge
/// one turns the scaling off, as before it existed).
fn compile_for(graph: &Graph, declared_range: Option<f64>) -> (Plan, fhec_compiler::CompileOutput) {
    let (literal, mut spec) = bootstrap_declaration(TEST_INSECURE_BOOT_N11).unwrap();
    if let Some(r) = declared_range {
        spec.max_abs_input = r;
    }
    let mut opts = options("TEST_INSECURE_N12_L8", 10).unwrap();
    opts.params_name = TEST_INSECURE_BOOT_N11.into();
    opts.params = literal;
    opts.bootstrap = Some(spec);
    let cal = frames(&[1, 8], 16, 21, AMPLITUDE).unwrap();
    let out = compile(graph.clone(), opts, cal, None, false).unwrap();
    (out.plan.clone(), out)
}

fn max_abs(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Per frame: (decrypted - reference, simulated - reference, decrypted - simulated), max over the
/// outputs, for `plan` on the test frames.
fn run_encrypted(
    graph: &Graph,
    plan: &Plan,
    test: &[Vec<fhec_ir::Tensor>],
) -> Vec<(f64, f64, f64)> {
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let keys = generate_keys(plan, &params, None).unwrap();
    let decryptor = PlanDecryptor::new(&params, keys.secret).unwrap();
    let executor = PlanExecutor::with_bootstrap(plan, &params, keys.eval, keys.bootstrap).unwrap();
    test.iter()
        .map(|f| {
            let x = f[0].data.clone();
            let cts =
                encrypt_inputs(plan, &params, &keys.public, std::slice::from_ref(&x)).unwrap();
            let run = executor.run(cts, &ExecOptions::default()).unwrap();
            let got = decryptor
                .decrypt_tensor(&plan.outputs[0], &run.outputs[0])
                .unwrap();
            let sim = simulate(plan, std::slice::from_ref(&x)).unwrap();
            let reference = interpret(graph, f).unwrap();
            (
                max_abs(&got, &reference[0].data),
                max_abs(&sim.outputs[0], &reference[0].data),
                max_abs(&got, &sim.outputs[0]),
            )
        })
        .collect()
}

#[test]
fn scaled_bootstrap_inputs_remove_the_evalmod_error_the_simulator_predicts() {
    let graph = linear_graph();
    let (unscaled, unscaled_out) = compile_for(&graph, Some(1e9));
    let (scaled, scaled_out) = compile_for(&graph, None);
    let boots = |p: &Plan| {
        p.instrs
            .iter()
            .filter(|i| matches!(i.op, CtOp::Bootstrap { .. }))
            .count()
    };
    assert!(boots(&unscaled) >= 1, "the plan does not bootstrap");
    assert_eq!(boots(&unscaled), boots(&scaled));
    let summary = scaled_out.state.bootstrap_inputs.clone().unwrap();
    assert!(summary.max_bound > 10.0, "{summary:?}");
    assert!(summary.max_factor > 1.5, "{summary:?}");
    assert_eq!(summary.unscaled, 0, "{summary:?}");
    assert_eq!(summary.folded + summary.inserted, summary.bootstraps);
    let none = unscaled_out.state.bootstrap_inputs.clone().unwrap();
    assert_eq!(none.folded + none.inserted, 0);
    // The scaled plan's bootstrap inputs are labelled below the waterline.
    let waterline = f64::from(scaled.params.log_default_scale);
    let low_label = scaled.instrs.iter().any(|i| {
        matches!(i.op, CtOp::Bootstrap { x, .. } if scaled.instrs.iter().any(|d| d.out == x && d.log_scale < waterline - 0.5))
    });
    assert!(low_label, "no bootstrap input labelled at Delta / B");

    let test = frames(&[1, 8], 4, 999, AMPLITUDE).unwrap();
    let before = run_encrypted(&graph, &unscaled, &test);
    let after = run_encrypted(&graph, &scaled, &test);
    eprintln!("unscaled (decrypted-ref, sim-ref, decrypted-sim): {before:?}");
    eprintln!("scaled   (decrypted-ref, sim-ref, decrypted-sim): {after:?}");
    let worst =
        |v: &[(f64, f64, f64)], f: fn(&(f64, f64, f64)) -> f64| v.iter().map(f).fold(0.0, f64::max);
    let (measured, predicted) = (worst(&before, |r| r.0), worst(&before, |r| r.1));
    // Unscaled, EvalMod's systematic error dominates the bootstrap's noise (~2e-7 here, the scaled
    // runs), and the coefficient-domain model predicts it within 2x (measured within 1% at
    // amplitude 40: 3.63e-6 vs 3.61e-6).
    assert!(measured > 2e-6, "unscaled error {measured:e}");
    assert!(
        predicted > measured / 2.0 && predicted < measured * 2.0,
        "predicted {predicted:e} vs measured {measured:e}"
    );
    // What the model leaves is the bootstrap's noise, well below the error it models.
    for &(m, _, residual) in &before {
        assert!(residual < m.max(1e-6) / 4.0, "{residual:e} of {m:e}");
    }
    // Scaled by B ~ 3 (the balance of B^-4 EvalMod against B x the noise): the simulator predicts
    // 1/B^4 of the error, and the decrypted result is several times closer.
    let (measured_scaled, predicted_scaled) = (worst(&after, |r| r.0), worst(&after, |r| r.1));
    assert!(predicted_scaled < predicted / 20.0, "{predicted_scaled:e}");
    // Measured: 3.1e-7 against 3.8e-5 (predicted 3.4e-7).
    assert!(
        measured_scaled < measured / 20.0,
        "scaled {measured_scaled:e} vs unscaled {measured:e}"
    );
}

/// The simulator's EvalMod model against the runtime's bootstrap of `preset` on messages of the
/// given magnitudes at the waterline, full packing (real slots): a constant (one coefficient holds it
/// all), an alternating one and a pseudo-random one (spread over every coefficient). Per shape and
/// magnitude: (shape, m, mean |error| measured, mean |error| predicted).
fn evalmod_model_against_the_runtime(
    preset: &str,
    model: fhec_ir::plan::EvalModError,
    magnitudes: &[f64],
) -> Vec<(&'static str, f64, f64, f64)> {
    use fhec_compiler::testutil::pseudo_random;
    use fhec_ir::plan::simulate::evalmod_model_of;
    use fhec_ir::plan::C64;
    use fhec_runtime::bootstrap::{generate_keys as boot_keys, BootstrapCircuit, Bootstrapper};
    use fhec_runtime::ckks::{Decryptor, Encoder, Encryptor, KeyGenerator};
    let preset = fhec_runtime::bootstrap::BootstrapPreset::named(preset).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let keys = boot_keys(&circuit, &mut keygen, &[], false).unwrap();
    let boot = Bootstrapper::new(circuit, keys).unwrap();
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
    let slots = 1usize << preset.boot.log_slots;
    let log_scale = params.default_scale().log2();
    let log_q0 = f64::from(preset.literal.log_q[0]);
    let random = pseudo_random(17, slots);
    let shapes: [(&str, Box<dyn Fn(usize) -> f64>); 3] = [
        ("constant", Box::new(|_| 1.0)),
        (
            "alternating",
            Box::new(|i| if i % 2 == 0 { 1.0 } else { -1.0 }),
        ),
        ("random", Box::new(move |i| random[i])),
    ];
    let mut rows = Vec::new();
    for (shape, f) in &shapes {
        for &m in magnitudes {
            let x: Vec<f64> = (0..slots).map(|i| m * f(i)).collect();
            let pt = encoder
                .encode_real(&x, slots, 0, params.default_scale())
                .unwrap();
            let out = boot.bootstrap(&enc.encrypt(&pt).unwrap()).unwrap();
            let got = encoder.decode_real(&dec.decrypt(&out).unwrap()).unwrap();
            let mean = |v: &mut dyn Iterator<Item = f64>| v.sum::<f64>() / slots as f64;
            let measured = mean(&mut got.iter().zip(&x).map(|(g, w)| (g - w).abs()));
            let z: Vec<C64> = x.iter().map(|&v| C64::real(v)).collect();
            let modelled = evalmod_model_of(&z, log_scale, log_q0, true, model);
            let predicted = mean(&mut modelled.iter().zip(&x).map(|(p, w)| (p.re - w).abs()));
            eprintln!("{shape} m {m}: measured {measured:.3e}, predicted {predicted:.3e}");
            rows.push((*shape, m, measured, predicted));
        }
    }
    rows
}

#[test]
fn the_evalmod_model_matches_the_runtime_bootstrap() {
    let rows = evalmod_model_against_the_runtime(
        TEST_INSECURE_BOOT_N11,
        fhec_ir::plan::EvalModError::ArcsineQuintic,
        &[8.0, 16.0, 32.0, 64.0],
    );
    for (shape, m, measured, predicted) in rows {
        // Where the systematic error is well above the bootstrap's noise (~2^-20 relative at
        // |m| <= 1, i.e. ~1e-6 m here), the model holds to 2x.
        if predicted > 1e-4 * m {
            assert!(
                measured > predicted / 2.0 && measured < predicted * 2.0,
                "{shape} m {m}: measured {measured:e}, predicted {predicted:e}"
            );
        }
    }
}

/// The same for the sine without arcsine (BOOT_N16_L14's circuit at 2^11): its cubic term is
/// ~2.5e-5 m^3 of a coefficient, so it shows from magnitude 1.
#[test]
fn the_sine_evalmod_model_matches_the_runtime_bootstrap() {
    let rows = evalmod_model_against_the_runtime(
        TEST_INSECURE_BOOT_N11_SINE,
        fhec_ir::plan::EvalModError::SineCubic,
        &[1.0, 2.0, 4.0, 8.0],
    );
    for (shape, m, measured, predicted) in rows {
        // Every row, to 1% plus the bootstrap's noise (2^-27.4 mean at 2^11, the refresh test;
        // 2^-26 bounds it): the model leaves out the quintic term, y^2 / 20 of the cubic one
        // (< 0.05% at m = 8). Measured: within 0.1% wherever the cubic term is above the noise
        // (e.g. constant m 8: 1.284e-2 against 1.285e-2; random m 2: 5.365e-8 against 5.362e-8).
        let tolerance = 0.01 * predicted + 2f64.powi(-26);
        assert!(
            (measured - predicted).abs() <= tolerance,
            "{shape} m {m}: measured {measured:e}, predicted {predicted:e}"
        );
    }
}
