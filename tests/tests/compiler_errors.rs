//! Compiler diagnostics: depth exhausted without bootstrapping, unsupported layers, tensors too large
//! for a ciphertext, and inputs outside the calibrated domain (reported by the simulator).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use fhec_compiler::testutil::{dense, frames, options};
use fhec_compiler::{compile, CompileError};
use fhec_ir::plan::{simulate, BootstrapSpec, CtOp};
use fhec_ir::{BinaryKind, Graph, Op};

fn relu_mlp() -> Graph {
    let mut g = Graph::new();
    let x = g.add_input("x", vec![1, 8]);
    let h = dense(&mut g, "fc1", x, 8, 8, 1).unwrap();
    let r = g.add_node("relu1", Op::Relu, &[h]).unwrap();
    let y = dense(&mut g, "fc2", r, 8, 2, 2).unwrap();
    g.add_output("y", y).unwrap();
    g
}

#[test]
fn depth_exhausted_names_the_node_and_the_depths() {
    let cal = frames(&[1, 8], 8, 1, 1.0).unwrap();
    let err = compile(
        relu_mlp(),
        options("TEST_INSECURE_N10_L4", 10).unwrap(),
        cal,
        None,
        false,
    )
    .unwrap_err();
    let text = err.to_string();
    match err {
        CompileError::InPass {
            pass: "manage-scales",
            source,
        } => match *source {
            CompileError::DepthExhausted {
                node,
                needed,
                available,
            } => {
                assert_eq!(available, 4);
                // fc1 (1) + composite minimax ReLU at 10 bits (13) + fc2 (1).
                assert_eq!(needed, 15);
                assert_eq!(node, "relu1");
            }
            other => panic!("unexpected {other:?}"),
        },
        other => panic!("unexpected {other:?}"),
    }
    assert!(text.contains("declare bootstrapping"), "{text}");
}

fn tanh_mlp(layers: usize) -> Graph {
    let mut g = Graph::new();
    let mut v = g.add_input("x", vec![1, 8]);
    for k in 0..layers {
        let h = dense(&mut g, &format!("fc{k}"), v, 8, 8, k as u64 + 1).unwrap();
        v = g.add_node(&format!("tanh{k}"), Op::Tanh, &[h]).unwrap();
    }
    let y = dense(&mut g, "out", v, 8, 2, 99).unwrap();
    g.add_output("y", y).unwrap();
    g
}

#[test]
fn declared_bootstrapping_places_bootstraps_and_simulates() {
    let cal = frames(&[1, 8], 8, 1, 1.0).unwrap();
    let mut opts = options("TEST_INSECURE_N12_L8", 8).unwrap();
    opts.bootstrap = Some(BootstrapSpec::new(8, 0, 1.0));
    let g = tanh_mlp(4);
    let out = compile(g.clone(), opts, cal, None, false).unwrap();
    let boots = out
        .plan
        .instrs
        .iter()
        .filter(|i| matches!(i.op, CtOp::Bootstrap { .. }))
        .count();
    let needed = out.report.depth_needed;
    assert!(
        needed > 8,
        "the test needs a circuit deeper than the chain ({needed})"
    );
    // Refreshing at layer inputs: about one bootstrap per 8 levels, never one per product.
    assert!(
        boots >= 1 && boots <= (needed as usize).div_ceil(4),
        "{boots} bootstraps for depth {needed}"
    );
    assert_eq!(out.report.bootstraps, boots);
    let test = frames(&[1, 8], 4, 99, 1.0).unwrap();
    for f in &test {
        let want = fhec_ir::interpret(&g, f).unwrap().remove(0);
        let sim = simulate(&out.plan, &[f[0].data.clone()]).unwrap();
        assert_eq!(sim.bootstraps, boots);
        for (a, b) in sim.outputs[0].iter().zip(&want.data) {
            // Four Tanh fits at 2^-8 through 8x8 layers of weights below 0.55: a few 1e-3 at most.
            assert!((a - b).abs() < 2e-2, "{a} vs {b}");
        }
    }
}

#[test]
fn unsupported_layers_are_refused_with_the_node_name() {
    let mut g = Graph::new();
    let x = g.add_input("x", vec![1, 4]);
    let y = g.add_input("z", vec![1, 4]);
    let d = g
        .add_node(
            "ratio",
            Op::Binary {
                kind: BinaryKind::Div,
            },
            &[x, y],
        )
        .unwrap();
    g.add_output("d", d).unwrap();
    let cal: Vec<Vec<fhec_ir::Tensor>> = frames(&[1, 4], 2, 1, 1.0)
        .unwrap()
        .into_iter()
        .map(|mut f| {
            let t = f[0].clone();
            f.push(t);
            f
        })
        .collect();
    let err = compile(
        g,
        options("TEST_INSECURE_N10_L4", 8).unwrap(),
        cal,
        None,
        false,
    )
    .unwrap_err();
    assert!(err.to_string().contains("\"ratio\""), "{err}");
    assert!(err.to_string().contains("division"), "{err}");

    // A tensor larger than the slot count (512 here).
    let mut g = Graph::new();
    let x = g.add_input("big", vec![1, 1000]);
    let y = dense(&mut g, "fc", x, 1000, 2, 1).unwrap();
    g.add_output("y", y).unwrap();
    let cal = frames(&[1, 1000], 2, 1, 1.0).unwrap();
    let err = compile(
        g,
        options("TEST_INSECURE_N10_L4", 8).unwrap(),
        cal,
        None,
        false,
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("does not fit in one ciphertext"),
        "{err}"
    );
}

#[test]
fn missing_calibration_is_an_error() {
    let err = compile(
        relu_mlp(),
        options("TEST_INSECURE_N10_L4", 8).unwrap(),
        Vec::new(),
        None,
        false,
    )
    .unwrap_err();
    assert!(err.to_string().contains("--calibration"), "{err}");
}

#[test]
fn inputs_outside_the_calibrated_domain_are_reported() {
    let mut g = Graph::new();
    let x = g.add_input("x", vec![1, 8]);
    let h = dense(&mut g, "fc1", x, 8, 8, 1).unwrap();
    let t = g.add_node("tanh1", Op::Tanh, &[h]).unwrap();
    g.add_output("y", t).unwrap();
    let cal = frames(&[1, 8], 16, 1, 1.0).unwrap();
    let out = compile(
        g,
        options("TEST_INSECURE_N12_L8", 8).unwrap(),
        cal,
        None,
        false,
    )
    .unwrap();
    let inside = frames(&[1, 8], 1, 2, 0.5).unwrap();
    assert!(simulate(&out.plan, &[inside[0][0].data.clone()])
        .unwrap()
        .domain_violations
        .is_empty());
    let outside = frames(&[1, 8], 1, 2, 6.0).unwrap();
    let sim = simulate(&out.plan, &[outside[0][0].data.clone()]).unwrap();
    assert_eq!(sim.domain_violations.len(), 1);
    assert!(sim.domain_violations[0].what.contains("tanh1"));
    assert!(
        sim.domain_violations[0].max > sim.domain_violations[0].hi
            || sim.domain_violations[0].min < sim.domain_violations[0].lo
    );
}
