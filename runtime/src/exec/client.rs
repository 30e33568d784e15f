//! The client side of a plan: key generation (only the keys the plan uses), input packing and encryption
//! with the public key, and decryption of outputs and block markers with the secret key.

use std::collections::{BTreeMap, BTreeSet};

use fhec_ir::plan::simulate::{decode_runs, encode_layout};
use fhec_ir::plan::{CtOp, Plan, TensorSignature};
use indicatif::ProgressBar;
use num_complex::Complex64;

use fhec_ir::ckks_params::CkksParamsLiteral;
use fhec_ir::plan::BootstrapSpec;

use crate::bootstrap::{
    BootstrapCircuit, BootstrapKeyGenerator, BootstrapPreset, BootstrappingKeys, SparseSwitchKey,
};
use crate::ckks::{
    Ciphertext, Decryptor, Encoder, Encryptor, EvaluationKeys, KeyGenerator, Parameters, PublicKey,
    SecretKey, SwitchingKey,
};
use crate::exec::error::ExecError;
use crate::ring::automorphism::{galois_element_for_conjugation, galois_element_for_rotation};

/// The three key sets of one plan.
#[derive(Debug)]
pub struct PlanKeys {
    pub secret: SecretKey,
    pub public: PublicKey,
    pub eval: EvaluationKeys,
    /// The sparse-secret encapsulation keys, when the plan bootstraps (server side, with `eval`).
    pub bootstrap: Option<EncapsulationKeys>,
}

/// The two keys bootstrapping needs besides the evaluation keys (they hold no secret).
#[derive(Clone, Debug, PartialEq)]
pub struct EncapsulationKeys {
    pub(crate) to_sparse: SparseSwitchKey,
    pub(crate) from_sparse: SwitchingKey,
}

impl EncapsulationKeys {
    /// The CKKS file of these keys (kind tag, parameter fingerprint, checksum; see `ckks::serial`).
    pub fn to_bytes(&self, params: &Parameters) -> Vec<u8> {
        crate::ckks::serial::encapsulation_keys_to_bytes(params, &self.to_sparse, &self.from_sparse)
    }

    pub fn from_bytes(
        params: &Parameters,
        bytes: &[u8],
    ) -> Result<Self, crate::error::RuntimeError> {
        let (to_sparse, from_sparse) =
            crate::ckks::serial::encapsulation_keys_from_bytes(params, bytes)?;
        Ok(Self {
            to_sparse,
            from_sparse,
        })
    }

    /// Joins these with the evaluation keys into the keys a `Bootstrapper` takes.
    pub(crate) fn join(self, eval: EvaluationKeys) -> BootstrappingKeys {
        BootstrappingKeys {
            eval,
            to_sparse: self.to_sparse,
            from_sparse: self.from_sparse,
        }
    }
}

/// Names of the bootstrapping presets a plan's parameters may be.
const BOOTSTRAP_PRESETS: [&str; 3] = [
    crate::bootstrap::params::BOOT_N16,
    crate::bootstrap::params::TEST_INSECURE_BOOT_N11,
    crate::bootstrap::params::TEST_INSECURE_BOOT_N11_SPARSE,
];

/// The bootstrapping preset whose CKKS literal is `literal`: a plan names its preset by its parameters
/// (each preset's chain is built for its circuit, so the literal determines the circuit).
pub fn bootstrap_preset_of(literal: &CkksParamsLiteral) -> Option<BootstrapPreset> {
    BOOTSTRAP_PRESETS
        .iter()
        .filter_map(|n| BootstrapPreset::named(n).ok())
        .find(|p| &p.literal == literal)
}

/// What a compiler needs to target the bootstrapping preset `name`: its CKKS literal and what its
/// bootstrap gives (output level from the circuit; inputs at any level, |m| <= 1, as
/// `Bootstrapper::bootstrap` states). The caller checks the literal's security.
pub fn bootstrap_declaration(name: &str) -> Result<(CkksParamsLiteral, BootstrapSpec), ExecError> {
    let preset = BootstrapPreset::named(name)?;
    let params = Parameters::new(
        &preset.literal,
        fhec_ir::ckks_params::AllowInsecure::YesForTestsOnly,
    )?;
    let circuit = BootstrapCircuit::new(&params, &preset.boot)?;
    let spec = BootstrapSpec {
        output_level: circuit.output_level() as u32,
        min_input_level: 0,
        max_abs_input: 1.0,
    };
    Ok((preset.literal, spec))
}

/// Whether the plan multiplies ciphertexts (and so needs the relinearisation key).
pub fn needs_relinearization(plan: &Plan) -> bool {
    plan.instrs
        .iter()
        .any(|i| matches!(i.op, CtOp::Relinearize { .. } | CtOp::MulCt { .. }))
}

/// Every key `generate_keys` makes for a plan, by kind (for the keygen report and progress bars).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KeyCounts {
    /// Distinct rotation (Galois) keys, the plan's and the bootstrapping circuit's together.
    pub rotations: usize,
    /// Of those, the ones only the bootstrapping circuit needs.
    pub bootstrap_rotations: usize,
    pub conjugation: bool,
    pub relinearization: bool,
    /// The two sparse-secret encapsulation keys of a bootstrapping plan (0 or 2).
    pub encapsulation: usize,
}

impl KeyCounts {
    /// All keys, the public key included.
    pub fn total(&self) -> u64 {
        1 + self.rotations as u64
            + u64::from(self.conjugation)
            + u64::from(self.relinearization)
            + self.encapsulation as u64
    }
}

/// What one plan's key generation makes: the Galois elements of its rotations, and for a bootstrapping
/// plan the circuit (whose keys `crate::bootstrap` generates: conjugation, relinearisation, the
/// encapsulation keys).
struct KeyPlan {
    /// Rotation Galois elements (the plan's and the circuit's), without the identity and conjugation.
    rotation_elements: Vec<u64>,
    bootstrap_rotations: usize,
    circuit: Option<BootstrapCircuit>,
    conjugation: bool,
    relinearization: bool,
}

impl KeyPlan {
    fn new(plan: &Plan, params: &Parameters) -> Result<Self, ExecError> {
        let n = params.n();
        let elements = |steps: &[i64]| -> BTreeSet<u64> {
            steps
                .iter()
                .map(|&k| galois_element_for_rotation(k, n))
                .filter(|&g| g != 1)
                .collect()
        };
        let plan_elements = elements(&plan.rotations);
        let first_bootstrap = plan
            .instrs
            .iter()
            .position(|i| matches!(i.op, CtOp::Bootstrap { .. }));
        let circuit = match first_bootstrap {
            None => None,
            Some(index) => {
                let preset =
                    bootstrap_preset_of(&plan.params).ok_or(ExecError::BootstrapUnsupported {
                        index,
                        node: ": the plan's parameters are no bootstrapping preset".into(),
                    })?;
                Some(BootstrapCircuit::new(params, &preset.boot)?)
            }
        };
        let circuit_elements = circuit
            .as_ref()
            .map(|c| elements(&c.rotations()))
            .unwrap_or_default();
        let bootstrap_rotations = circuit_elements.difference(&plan_elements).count();
        let all: BTreeSet<u64> = plan_elements.union(&circuit_elements).copied().collect();
        let conjugation_element = galois_element_for_conjugation(n);
        let bootstrapping = circuit.is_some();
        Ok(Self {
            rotation_elements: all
                .into_iter()
                .filter(|&g| g != conjugation_element)
                .collect(),
            bootstrap_rotations,
            circuit,
            conjugation: plan.needs_conjugation || bootstrapping,
            relinearization: needs_relinearization(plan) || bootstrapping,
        })
    }

    fn counts(&self) -> KeyCounts {
        KeyCounts {
            rotations: self.rotation_elements.len(),
            bootstrap_rotations: self.bootstrap_rotations,
            conjugation: self.conjugation,
            relinearization: self.relinearization,
            encapsulation: if self.circuit.is_some() { 2 } else { 0 },
        }
    }
}

/// Every key `generate_keys` makes for `plan`, by kind.
pub fn key_counts(plan: &Plan, params: &Parameters) -> Result<KeyCounts, ExecError> {
    Ok(KeyPlan::new(plan, params)?.counts())
}

/// Generates a fresh secret key, the public key, and exactly the evaluation keys the plan uses: the
/// relinearisation key if it multiplies ciphertexts, one Galois key per rotation step, and the
/// conjugation key if it conjugates; for a bootstrapping plan also the circuit's rotation keys,
/// conjugation, relinearisation and the two encapsulation keys. `progress` advances once per key
/// (`key_counts(..).total()` in all).
pub fn generate_keys(
    plan: &Plan,
    params: &Parameters,
    progress: Option<&ProgressBar>,
) -> Result<PlanKeys, ExecError> {
    let key_plan = KeyPlan::new(plan, params)?;
    let tick = |k: u64| {
        if let Some(pb) = progress {
            pb.inc(k);
        }
    };
    let mut keygen = KeyGenerator::new(params)?;
    let public = keygen.public_key();
    tick(1);
    let mut galois = BTreeMap::new();
    for &g in &key_plan.rotation_elements {
        galois.insert(g, keygen.galois_key(g));
        tick(1);
    }
    if let Some(circuit) = &key_plan.circuit {
        // The bootstrapping module makes conjugation, relinearisation and the encapsulation keys (the
        // rotation keys are all made above, so that the bar counts each of them).
        if let Some(pb) = progress {
            pb.set_message("conjugation, relinearisation, encapsulation keys");
        }
        let BootstrappingKeys {
            eval,
            to_sparse,
            from_sparse,
        } = BootstrapKeyGenerator::new(&mut keygen)?.generate(
            &[],
            circuit.boot_params().ephemeral_hamming_weight,
            circuit.boot_params().ephemeral_prime_bits,
            false,
        )?;
        tick(4);
        if let Some(pb) = progress {
            pb.set_message("");
        }
        galois.extend(eval.galois);
        return Ok(PlanKeys {
            secret: keygen.into_secret_key(),
            public,
            eval: EvaluationKeys {
                fingerprint: eval.fingerprint,
                relin: eval.relin,
                galois,
            },
            bootstrap: Some(EncapsulationKeys {
                to_sparse,
                from_sparse,
            }),
        });
    }
    if key_plan.conjugation {
        let g = galois_element_for_conjugation(params.n());
        galois.insert(g, keygen.galois_key(g));
        tick(1);
    }
    let relin = if key_plan.relinearization {
        let k = keygen.relin_key();
        tick(1);
        Some(k)
    } else {
        None
    };
    let eval = EvaluationKeys {
        fingerprint: params.fingerprint(),
        relin,
        galois,
    };
    Ok(PlanKeys {
        secret: keygen.into_secret_key(),
        public,
        eval,
        bootstrap: None,
    })
}

fn numel(sig: &TensorSignature) -> usize {
    sig.shape.iter().product()
}

/// Packs each input tensor (flat, row-major) into slot vectors per the plan's signatures (each layout
/// replicated with its period), encodes them at the stated level and scale and encrypts them with the
/// public key. Returns `[input][ct]`.
pub fn encrypt_inputs(
    plan: &Plan,
    params: &Parameters,
    public: &PublicKey,
    inputs: &[Vec<f64>],
) -> Result<Vec<Vec<Ciphertext>>, ExecError> {
    if inputs.len() != plan.inputs.len() {
        return Err(ExecError::Inputs {
            what: format!(
                "the plan takes {} input tensor(s), got {}",
                plan.inputs.len(),
                inputs.len()
            ),
        });
    }
    let encoder = Encoder::new(params);
    let mut encryptor = Encryptor::new(params, public.clone())?;
    let mut out = Vec::with_capacity(inputs.len());
    for (sig, data) in plan.inputs.iter().zip(inputs) {
        if data.len() != numel(sig) {
            return Err(ExecError::Inputs {
                what: format!(
                    "input \"{}\" has shape {:?} ({} values), got {} values",
                    sig.name,
                    sig.shape,
                    numel(sig),
                    data.len()
                ),
            });
        }
        let mut cts = Vec::with_capacity(sig.cts.len());
        for packed in &sig.cts {
            let slots: Vec<Complex64> = encode_layout(packed, data, plan.slots)
                .into_iter()
                .map(|c| Complex64::new(c.re, c.im))
                .collect();
            let pt = encoder.encode_complex(
                &slots,
                plan.slots,
                packed.level as usize,
                packed.log_scale.exp2(),
            )?;
            cts.push(encryptor.encrypt(&pt)?);
        }
        out.push(cts);
    }
    Ok(out)
}

/// The client's decryption side.
#[derive(Debug)]
pub struct PlanDecryptor {
    decryptor: Decryptor,
    encoder: Encoder,
}

impl PlanDecryptor {
    pub fn new(params: &Parameters, secret: SecretKey) -> Result<Self, ExecError> {
        Ok(Self {
            decryptor: Decryptor::new(secret)?,
            encoder: Encoder::new(params),
        })
    }

    /// The slot values of one ciphertext.
    pub fn decrypt_slots(&self, ct: &Ciphertext) -> Result<Vec<Complex64>, ExecError> {
        let pt = self.decryptor.decrypt(ct)?;
        Ok(self.encoder.decode_complex(&pt)?)
    }

    /// Reads a tensor (flat, row-major) out of its ciphertexts, per its layout.
    pub fn decrypt_tensor(
        &self,
        sig: &TensorSignature,
        cts: &[Ciphertext],
    ) -> Result<Vec<f64>, ExecError> {
        if cts.len() != sig.cts.len() {
            return Err(ExecError::Inputs {
                what: format!(
                    "tensor \"{}\" is held in {} ciphertext(s), got {}",
                    sig.name,
                    sig.cts.len(),
                    cts.len()
                ),
            });
        }
        let mut out = vec![0.0; numel(sig)];
        for (packed, ct) in sig.cts.iter().zip(cts) {
            let slots: Vec<fhec_ir::plan::C64> = self
                .decrypt_slots(ct)?
                .into_iter()
                .map(|c| fhec_ir::plan::C64::new(c.re, c.im))
                .collect();
            decode_runs(&packed.runs, &slots, &mut out);
        }
        Ok(out)
    }
}
