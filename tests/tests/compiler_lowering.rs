//! Linear lowerings against independent references: the BSGS diagonal matvec against a dense f64
//! matrix-vector product, the packed convolution against direct convolution and the IR interpreter.
//! No approximation is involved, so the simulated plan must match to f64 rounding.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use fhec_compiler::lower::conv::{conv_direct, ConvGeometry};
use fhec_compiler::testutil::{frames, options, pseudo_random};
use fhec_compiler::{compile, CompileOutput};
use fhec_ir::plan::simulate;
use fhec_ir::{interpret, Graph, Op, Tensor};

/// Sums of at most a few hundred products of values below 2 in magnitude: f64 rounding stays below 1e-12;
/// 1e-9 leaves room without hiding a wrong diagonal (which is off by O(1)).
const EXACT: f64 = 1e-9;

fn compile_graph(g: &Graph, input_shape: &[usize]) -> CompileOutput {
    let cal = frames(input_shape, 4, 5, 1.0).unwrap();
    compile(
        g.clone(),
        options("TEST_INSECURE_N10_L4", 8).unwrap(),
        cal,
        None,
        false,
    )
    .unwrap()
}

#[test]
fn gemm_lowering_matches_dense_matvec() {
    // Square, wide, tall, non-powers of two, and 1-wide shapes; output periods below and above the input's.
    for (ins, outs) in [
        (8, 8),
        (5, 3),
        (3, 12),
        (20, 7),
        (64, 2),
        (2, 64),
        (100, 30),
        (1, 9),
        (9, 1),
    ] {
        let w = pseudo_random(ins as u64 * 31 + outs as u64, ins * outs);
        let bias = pseudo_random(7, outs);
        let mut g = Graph::new();
        let x = g.add_input("x", vec![1, ins]);
        let y = g
            .add_node(
                "fc",
                Op::Dense {
                    weight: Tensor::new(vec![outs, ins], w.clone()).unwrap(),
                    bias: bias.clone(),
                },
                &[x],
            )
            .unwrap();
        g.add_output("y", y).unwrap();
        let out = compile_graph(&g, &[1, ins]);
        for seed in 0..3 {
            let xv = pseudo_random(100 + seed, ins);
            let want: Vec<f64> = (0..outs)
                .map(|o| bias[o] + (0..ins).map(|i| w[o * ins + i] * xv[i]).sum::<f64>())
                .collect();
            let got = simulate(&out.plan, &[xv]).unwrap().outputs.remove(0);
            for (a, b) in got.iter().zip(&want) {
                assert!((a - b).abs() < EXACT, "{ins}->{outs}: {a} vs {b}");
            }
        }
        // Only the rotations the plan uses are keys, and the plan needs one level.
        assert_eq!(out.report.depth_needed, 1, "{ins}->{outs}");
    }
}

#[test]
fn packed_conv_matches_direct_convolution() {
    // (C, H, W, O, k, stride, pads [t, l, b, r])
    type Case = (usize, usize, usize, usize, usize, usize, [usize; 4]);
    let cases: [Case; 7] = [
        (1, 6, 6, 2, 3, 1, [0; 4]),
        (2, 7, 5, 3, 3, 2, [1; 4]),
        (3, 8, 8, 2, 2, 2, [0; 4]),
        (1, 9, 9, 1, 4, 3, [1, 2, 0, 1]),
        (2, 6, 10, 4, 1, 1, [0; 4]),
        (1, 10, 15, 2, 8, 2, [0; 4]),
        (4, 5, 5, 3, 3, 1, [1, 1, 1, 1]),
    ];
    for (c, h, w, o, k, s, pads) in cases {
        let weight = Tensor::new(
            vec![o, c, k, k],
            pseudo_random((c * 100 + h * 10 + k) as u64, o * c * k * k),
        )
        .unwrap();
        let bias = pseudo_random(3, o);
        let mut g = Graph::new();
        let x = g.add_input("x", vec![1, c, h, w]);
        let op = Op::Conv {
            weight: weight.clone(),
            bias: bias.clone(),
            strides: [s, s],
            pads,
            dilations: [1, 1],
        };
        let y = g.add_node("conv", op, &[x]).unwrap();
        g.add_output("y", y).unwrap();
        let out = compile_graph(&g, &[1, c, h, w]);
        let geom = ConvGeometry {
            in_c: c,
            in_h: h,
            in_w: w,
            out_c: o,
            k_h: k,
            k_w: k,
            stride: [s, s],
            pads,
            dilation: [1, 1],
        };
        let xv = pseudo_random(77, c * h * w);
        let direct = conv_direct(&geom, &weight, &bias, &xv);
        let interp = interpret(&g, &[Tensor::new(vec![1, c, h, w], xv.clone()).unwrap()])
            .unwrap()
            .remove(0);
        let got = simulate(&out.plan, &[xv]).unwrap().outputs.remove(0);
        assert_eq!(got.len(), direct.len());
        for ((a, b), r) in got.iter().zip(&direct).zip(&interp.data) {
            assert!(
                (a - b).abs() < EXACT && (b - r).abs() < EXACT,
                "case {c}x{h}x{w} k{k} s{s}: {a} {b} {r}"
            );
        }
    }
}

/// Three convolutions and a Dense on a 512-slot ring: the first output (8 x 12 x 12 = 1152 values)
/// spans several ciphertexts, so the multi-ciphertext diagonals, the per-ciphertext bias and the Dense
/// over several gapped inputs are all exercised; strides 1-3, padding and dilation; compared with
/// direct convolution and the interpreter. Linear only, so the match is to f64 rounding.
#[test]
fn gapped_multi_ciphertext_convolutions_match_direct_convolution() {
    let geoms = [
        ConvGeometry {
            in_c: 3,
            in_h: 12,
            in_w: 12,
            out_c: 8,
            k_h: 3,
            k_w: 3,
            stride: [1, 1],
            pads: [1, 1, 1, 1],
            dilation: [1, 1],
        },
        ConvGeometry {
            in_c: 8,
            in_h: 12,
            in_w: 12,
            out_c: 5,
            k_h: 3,
            k_w: 2,
            stride: [2, 3],
            pads: [2, 0, 1, 1],
            dilation: [2, 1],
        },
    ];
    let mut g = Graph::new();
    let x = g.add_input("x", vec![1, 3, 12, 12]);
    let mut v = x;
    let mut weights = Vec::new();
    for (k, geom) in geoms.iter().enumerate() {
        let w = Tensor::new(
            vec![geom.out_c, geom.in_c, geom.k_h, geom.k_w],
            pseudo_random(40 + k as u64, geom.out_c * geom.in_c * geom.k_h * geom.k_w),
        )
        .unwrap();
        let bias = pseudo_random(50 + k as u64, geom.out_c);
        let op = Op::Conv {
            weight: w.clone(),
            bias: bias.clone(),
            strides: geom.stride,
            pads: geom.pads,
            dilations: geom.dilation,
        };
        v = g.add_node(&format!("conv{k}"), op, &[v]).unwrap();
        weights.push((w, bias));
    }
    let (oh, ow) = (geoms[1].out_h(), geoms[1].out_w());
    let flat_n = 5 * oh * ow;
    let f = g
        .add_node(
            "flat",
            Op::Reshape {
                shape: vec![1, flat_n],
            },
            &[v],
        )
        .unwrap();
    let wd = pseudo_random(60, 3 * flat_n);
    let bd = pseudo_random(61, 3);
    let y = g
        .add_node(
            "fc",
            Op::Dense {
                weight: Tensor::new(vec![3, flat_n], wd.clone()).unwrap(),
                bias: bd.clone(),
            },
            &[f],
        )
        .unwrap();
    g.add_output("y", y).unwrap();
    let out = compile_graph(&g, &[1, 3, 12, 12]);
    // conv0's output ciphertexts 1 and 2 have diagonals (labels "<node>.d<out ct>.<in ct>.<rotation>").
    for label in ["conv0.d1.", "conv0.d2.", "conv1.d0.1."] {
        assert!(
            out.plan
                .constants
                .iter()
                .any(|c| c.label.starts_with(label)),
            "no {label} diagonal: the multi-ciphertext path was not taken"
        );
    }
    for seed in 0..2 {
        let xv = pseudo_random(90 + seed, 3 * 12 * 12);
        let mut want = xv.clone();
        for (geom, (w, b)) in geoms.iter().zip(&weights) {
            want = conv_direct(geom, w, b, &want);
        }
        let want: Vec<f64> = (0..3)
            .map(|o| {
                bd[o]
                    + (0..flat_n)
                        .map(|i| wd[o * flat_n + i] * want[i])
                        .sum::<f64>()
            })
            .collect();
        let interp = interpret(&g, &[Tensor::new(vec![1, 3, 12, 12], xv.clone()).unwrap()])
            .unwrap()
            .remove(0);
        let got = simulate(&out.plan, &[xv]).unwrap().outputs.remove(0);
        for ((a, b), r) in got.iter().zip(&want).zip(&interp.data) {
            assert!(
                (a - b).abs() < EXACT && (b - r).abs() < EXACT,
                "{a} {b} {r}"
            );
        }
    }
}

/// The output layouts of strided, padded and multiplexed convolutions give every element its own slot,
/// on several ciphertexts when the slots run out; a clash is reported.
#[test]
fn conv_output_layouts_are_valid() {
    use fhec_compiler::lower::layout::GridLayout;
    for slots in [256usize, 1024, 32768] {
        for (c, h, w, o, k, s, p) in [
            (1usize, 50usize, 150usize, 32usize, 8usize, 4usize, 0usize),
            (3, 9, 9, 7, 3, 2, 1),
            (2, 6, 6, 40, 2, 1, 0),
            (4, 10, 10, 6, 3, 3, 2),
        ] {
            let Ok(input) = GridLayout::contiguous(c, h, w, slots) else {
                assert!(h * w > slots);
                continue;
            };
            input.validate(slots).unwrap();
            let geom = ConvGeometry {
                in_c: c,
                in_h: h,
                in_w: w,
                out_c: o,
                k_h: k,
                k_w: k,
                stride: [s, s],
                pads: [p; 4],
                dilation: [1, 1],
            };
            match input.conv_output(&geom, slots) {
                Ok(out) => {
                    out.validate(slots).unwrap();
                    assert_eq!(out.places.len(), o);
                    assert_eq!(out.row_step, s * input.row_step);
                    // A second layer on the gapped layout is valid too.
                    let g2 = ConvGeometry {
                        in_c: o,
                        in_h: geom.out_h(),
                        in_w: geom.out_w(),
                        out_c: 5,
                        k_h: 1,
                        k_w: 1,
                        stride: [1, 1],
                        pads: [0; 4],
                        dilation: [1, 1],
                    };
                    out.conv_output(&g2, slots)
                        .unwrap()
                        .validate(slots)
                        .unwrap();
                }
                Err(m) => assert!(slots < 1024, "{m}"),
            }
        }
    }
    let mut clash = GridLayout::contiguous(2, 3, 3, 64).unwrap();
    clash.places[1].base = 2;
    assert!(clash.validate(64).unwrap_err().contains("shares slot"));
}

/// `--conv hft` reaches the frequency-domain lowering through the pipeline (the lower pass calls
/// `lower::hft::lower_conv_hft`); the simulated plan matches direct convolution. HFT goes through a
/// DFT with complex twiddles, so the match is to 1e-9 (f64 rounding over a few hundred terms), not exact.
#[test]
fn hft_choice_is_lowered_by_the_pipeline() {
    let geom = ConvGeometry {
        in_c: 2,
        in_h: 6,
        in_w: 6,
        out_c: 3,
        k_h: 3,
        k_w: 3,
        stride: [1, 1],
        pads: [0; 4],
        dilation: [1, 1],
    };
    let w = Tensor::new(vec![3, 2, 3, 3], pseudo_random(5, 54)).unwrap();
    let bias = pseudo_random(6, 3);
    let mut g = Graph::new();
    let x = g.add_input("x", vec![1, 2, 6, 6]);
    let op = Op::Conv {
        weight: w.clone(),
        bias: bias.clone(),
        strides: [1, 1],
        pads: [0; 4],
        dilations: [1, 1],
    };
    let y = g.add_node("conv", op, &[x]).unwrap();
    g.add_output("y", y).unwrap();
    let mut opts = options("TEST_INSECURE_N12_L8", 8).unwrap();
    opts.conv = fhec_compiler::ConvStrategy::Hft;
    let out = compile(
        g,
        opts,
        frames(&[1, 2, 6, 6], 4, 5, 1.0).unwrap(),
        None,
        false,
    )
    .unwrap();
    assert!(out.report.convolutions.iter().all(|c| c.lowering == "hft"));
    // The frequency-domain circuit (DFT levels, spectra, inverse) is far longer than the packed
    // lowering's 9 taps per channel pair would be.
    assert!(out.plan.instrs.len() > 20);
    let xv = pseudo_random(8, 72);
    let want = conv_direct(&geom, &w, &bias, &xv);
    let got = simulate(&out.plan, &[xv]).unwrap().outputs.remove(0);
    assert_eq!(got.len(), want.len());
    for (a, b) in got.iter().zip(&want) {
        assert!((a - b).abs() < 1e-9, "{a} vs {b}");
    }
}

/// The gapped layout through real CKKS (N = 2^12, 2048 slots): the first convolution's 3072 outputs
/// span two ciphertexts, its diagonals are runs constants that the executor encodes through
/// `ConstData::at`, and a Dense reads the gapped result. Decrypted outputs match the simulator.
#[test]
fn gapped_multi_ciphertext_plan_runs_encrypted() {
    use fhec_ir::ckks_params::AllowInsecure;
    use fhec_runtime::ckks::Parameters;
    use fhec_runtime::exec::{
        encrypt_inputs, generate_keys, ExecOptions, PlanDecryptor, PlanExecutor,
    };

    let mut g = Graph::new();
    let x = g.add_input("x", vec![1, 3, 16, 16]);
    let c1 = g
        .add_node(
            "conv1",
            Op::Conv {
                weight: Tensor::new(vec![12, 3, 3, 3], pseudo_random(11, 324)).unwrap(),
                bias: pseudo_random(12, 12),
                strides: [1, 1],
                pads: [1; 4],
                dilations: [1, 1],
            },
            &[x],
        )
        .unwrap();
    let c2 = g
        .add_node(
            "conv2",
            Op::Conv {
                weight: Tensor::new(vec![4, 12, 2, 2], pseudo_random(13, 192)).unwrap(),
                bias: pseudo_random(14, 4),
                strides: [2, 2],
                pads: [0; 4],
                dilations: [1, 1],
            },
            &[c1],
        )
        .unwrap();
    let f = g
        .add_node(
            "flat",
            Op::Reshape {
                shape: vec![1, 256],
            },
            &[c2],
        )
        .unwrap();
    let y = g
        .add_node(
            "fc",
            Op::Dense {
                weight: Tensor::new(vec![3, 256], pseudo_random(15, 768)).unwrap(),
                bias: pseudo_random(16, 3),
            },
            &[f],
        )
        .unwrap();
    g.add_output("y", y).unwrap();
    let out = compile(
        g,
        options("TEST_INSECURE_N12_L8", 8).unwrap(),
        frames(&[1, 3, 16, 16], 2, 5, 1.0).unwrap(),
        None,
        false,
    )
    .unwrap();
    let plan = &out.plan;
    assert!(plan
        .constants
        .iter()
        .any(|c| c.label.starts_with("conv1.d1.")));
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let keys = generate_keys(plan, &params, None).unwrap();
    let decryptor = PlanDecryptor::new(&params, keys.secret).unwrap();
    let executor = PlanExecutor::new(plan, &params, keys.eval).unwrap();
    let xv = pseudo_random(17, 768);
    let cts = encrypt_inputs(plan, &params, &keys.public, std::slice::from_ref(&xv)).unwrap();
    let run = executor.run(cts, &ExecOptions::default()).unwrap();
    let got = decryptor
        .decrypt_tensor(&plan.outputs[0], &run.outputs[0])
        .unwrap();
    let sim = simulate(plan, std::slice::from_ref(&xv))
        .unwrap()
        .outputs
        .remove(0);
    let magnitude = sim.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    for (a, b) in got.iter().zip(&sim) {
        // Three levels of products at scale 2^40 and N = 2^12 leave about 2^-25 relative noise;
        // 2^-14 of the output magnitude is a loose bound that a wrong diagonal (O(1) off) still fails.
        assert!(
            (a - b).abs() < magnitude * 2f64.powi(-14),
            "{a} vs {b} (magnitude {magnitude})"
        );
    }
}
