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

/// A Dense over a sparse gapped layout (a stride-3 convolution's output) uses shifted copies of its
/// input (`lower_dense_layout`'s copies): fewer diagonals than output rows, and still the exact
/// product against direct convolution and a dense f64 matvec. Rows 40 (not a power of two), on the
/// 512-slot ring; a second case with a 2-row output (no copies possible beyond 2).
#[test]
fn dense_over_sparse_layout_uses_input_copies_and_stays_exact() {
    for rows in [40usize, 2] {
        let geom = ConvGeometry {
            in_c: 1,
            in_h: 12,
            in_w: 12,
            out_c: 2,
            k_h: 3,
            k_w: 3,
            stride: [3, 3],
            pads: [0; 4],
            dilation: [1, 1],
        };
        let w = Tensor::new(vec![2, 1, 3, 3], pseudo_random(5, 18)).unwrap();
        let bias = pseudo_random(6, 2);
        let mut g = Graph::new();
        let x = g.add_input("x", vec![1, 1, 12, 12]);
        let op = Op::Conv {
            weight: w.clone(),
            bias: bias.clone(),
            strides: geom.stride,
            pads: geom.pads,
            dilations: geom.dilation,
        };
        let v = g.add_node("conv", op, &[x]).unwrap();
        let flat_n = 2 * geom.out_h() * geom.out_w();
        let f = g
            .add_node(
                "flat",
                Op::Reshape {
                    shape: vec![1, flat_n],
                },
                &[v],
            )
            .unwrap();
        let wd = pseudo_random(70 + rows as u64, rows * flat_n);
        let bd = pseudo_random(71, rows);
        let y = g
            .add_node(
                "fc",
                Op::Dense {
                    weight: Tensor::new(vec![rows, flat_n], wd.clone()).unwrap(),
                    bias: bd.clone(),
                },
                &[f],
            )
            .unwrap();
        g.add_output("y", y).unwrap();
        let out = compile_graph(&g, &[1, 1, 12, 12]);
        let diagonals = out
            .plan
            .constants
            .iter()
            .filter(|c| c.label.starts_with("fc.d0."))
            .count();
        let d_out = rows.next_power_of_two();
        if rows > 2 {
            assert!(
                diagonals < d_out,
                "{diagonals} diagonals for {d_out} output slots: the input copies were not used"
            );
        }
        for seed in 0..3 {
            let xv = pseudo_random(300 + seed, 144);
            let c = conv_direct(&geom, &w, &bias, &xv);
            let want: Vec<f64> = (0..rows)
                .map(|o| bd[o] + (0..flat_n).map(|i| wd[o * flat_n + i] * c[i]).sum::<f64>())
                .collect();
            let got = simulate(&out.plan, &[xv]).unwrap().outputs.remove(0);
            assert_eq!(got.len(), rows);
            for (a, b) in got.iter().zip(&want) {
                assert!((a - b).abs() < EXACT, "rows {rows}: {a} vs {b}");
            }
        }
    }
}

/// The small navigation model's convolution chain (50 x 150 frame, 8x8 stride 4, 4x4 stride 2,
/// 3x3 stride 1; fewer channels) and a Dense, on the 32768-slot ring of the real parameters, linear
/// only: exact against direct convolution and an f64 matvec. The last convolution's input is
/// sparse, so it runs on shifted copies of its input (fewer products than rotations of its
/// diagonals, `lower::conv::copies_plan`); the first's input fills its period, so it does not.
#[test]
fn navigation_shaped_conv_chain_with_input_copies_is_exact() {
    use fhec_compiler::lower::conv::{conv_diagonals, copies_plan};
    use fhec_compiler::lower::layout::GridLayout;
    let slots = 32768;
    let geoms = [
        ConvGeometry {
            in_c: 1,
            in_h: 50,
            in_w: 150,
            out_c: 8,
            k_h: 8,
            k_w: 8,
            stride: [4, 4],
            pads: [0; 4],
            dilation: [1, 1],
        },
        ConvGeometry {
            in_c: 8,
            in_h: 11,
            in_w: 36,
            out_c: 16,
            k_h: 4,
            k_w: 4,
            stride: [2, 2],
            pads: [0; 4],
            dilation: [1, 1],
        },
        ConvGeometry {
            in_c: 16,
            in_h: 4,
            in_w: 17,
            out_c: 16,
            k_h: 3,
            k_w: 3,
            stride: [1, 1],
            pads: [0; 4],
            dilation: [1, 1],
        },
    ];
    let mut g = Graph::new();
    let x = g.add_input("x", vec![1, 1, 50, 150]);
    let mut v = x;
    let mut weights = Vec::new();
    for (k, geom) in geoms.iter().enumerate() {
        let w = Tensor::new(
            vec![geom.out_c, geom.in_c, geom.k_h, geom.k_w],
            pseudo_random(140 + k as u64, geom.out_c * geom.in_c * geom.k_h * geom.k_w),
        )
        .unwrap();
        let bias = pseudo_random(150 + k as u64, geom.out_c);
        let op = Op::Conv {
            weight: w.clone(),
            bias: bias.clone(),
            strides: geom.stride,
            pads: geom.pads,
            dilations: geom.dilation,
        };
        v = g.add_node(&format!("c{k}"), op, &[v]).unwrap();
        weights.push((w, bias));
    }
    let flat_n = 16 * 2 * 15;
    let f = g
        .add_node(
            "flat",
            Op::Reshape {
                shape: vec![1, flat_n],
            },
            &[v],
        )
        .unwrap();
    let rows = 24;
    let wd = pseudo_random(160, rows * flat_n);
    let bd = pseudo_random(161, rows);
    let y = g
        .add_node(
            "fc",
            Op::Dense {
                weight: Tensor::new(vec![rows, flat_n], wd.clone()).unwrap(),
                bias: bd.clone(),
            },
            &[f],
        )
        .unwrap();
    g.add_output("y", y).unwrap();
    let cal = frames(&[1, 1, 50, 150], 2, 5, 1.0).unwrap();
    let out = compile(g.clone(), options("N16_L30", 8).unwrap(), cal, None, false).unwrap();

    // Which layers take the copies: the layouts the lowering sees, from the encryptor's packing.
    let mut layout = GridLayout::contiguous(1, 50, 150, slots).unwrap();
    let mut uses_copies = Vec::new();
    for (geom, (w, _)) in geoms.iter().zip(&weights) {
        let o = layout.conv_output(geom, slots).unwrap();
        let diags = conv_diagonals(geom, w, 1.0, &layout, &o);
        let plan = copies_plan(&layout, &o, &diags, slots);
        uses_copies.push((plan.is_some(), diags.len()));
        layout = match plan {
            Some(p) => GridLayout {
                replica_period: o.replica_period / p.regions(),
                ..o
            },
            None => o,
        };
        layout.validate(slots).unwrap();
    }
    // The first layer's input fills its period (7500 of 8192 slots): no room for copies.
    assert!(
        !uses_copies[0].0 && uses_copies[2].0,
        "copies: {uses_copies:?}"
    );
    for (layer, (copies, rotations)) in uses_copies.iter().enumerate() {
        let node = out
            .plan
            .nodes
            .iter()
            .position(|n| *n == format!("c{layer}"))
            .unwrap() as u32;
        let products = out
            .plan
            .instrs
            .iter()
            .filter(|i| {
                i.node == Some(node) && matches!(i.op, fhec_ir::plan::CtOp::MulPlain { .. })
            })
            .count();
        // Without copies every distinct rotation is one product; the copies share them.
        if *copies {
            assert!(
                products < *rotations,
                "c{layer}: {products} products, {uses_copies:?}"
            );
        } else {
            assert_eq!(products, *rotations, "c{layer}");
        }
    }

    for seed in 0..2 {
        let xv = pseudo_random(400 + seed, 7500);
        let mut want = xv.clone();
        for (geom, (w, b)) in geoms.iter().zip(&weights) {
            want = conv_direct(geom, w, b, &want);
        }
        let want: Vec<f64> = (0..rows)
            .map(|o| {
                bd[o]
                    + (0..flat_n)
                        .map(|i| wd[o * flat_n + i] * want[i])
                        .sum::<f64>()
            })
            .collect();
        let got = simulate(&out.plan, &[xv]).unwrap().outputs.remove(0);
        for (a, b) in got.iter().zip(&want) {
            // Sums of ~10^4 products of values of a few units: f64 rounding ~1e-11.
            assert!((a - b).abs() < 1e-8, "{a} vs {b}");
        }
    }
}
