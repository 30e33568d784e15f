"""Time OpenFHE's CKKS bootstrapping (EvalBootstrap) for fhec's `bench bootstrap`.

Setup (method-notes §7): FLEXIBLEAUTO, uniform ternary secret, scaling mod 59 bits, first mod
60 bits (OpenFHE's own bootstrapping setting for 64-bit words), HYBRID key switching with
OpenFHE's default dnum, level budget [3, 3], N/2 slots (full packing), multiplicative depth =
bootstrapping depth + --levels-after. Security HEStd_128_classic if OpenFHE accepts the modulus,
otherwise HEStd_NotSet with a note on stderr (at N=2^16 and 10 levels left it does not accept).

The input is N/2 uniform reals in [-1, 1] encrypted with one level left. Reported: median time
of --reps EvalBootstrap calls after one warm-up call; mean precision in bits, -log2 of the mean
absolute error over all slots of all calls; the median call's process CPU time (openfhe_cpu_ms);
peak RSS of the process (ru_maxrss) in bytes;
levels left for computation after bootstrapping.

Run with bench/.venv-openfhe/bin/python (see bench/README.md for the --json contract):
  bootstrap_bench.py [--log-n 16] [--levels-after 10] [--reps 3] [--threads 1] [--json]
"""

import argparse
import json
import math
import os
import resource
import statistics
import sys
import time

LEVEL_BUDGET = [3, 3]
SCALE_BITS = 59
FIRST_MOD_BITS = 60


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log-n", type=int, default=16, choices=[12, 13, 14, 15, 16],
                        help="log2 ring degree; 12 or 13 for a quick check")
    parser.add_argument("--levels-after", type=int, default=10,
                        help="levels to keep for computation after bootstrapping")
    parser.add_argument("--reps", type=int, default=3, help="timed calls (median taken)")
    parser.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS for OpenFHE")
    parser.add_argument("--json", action="store_true", help="print a JSON list of rows")
    args = parser.parse_args()
    if args.reps < 1 or args.threads < 1 or args.levels_after < 0:
        parser.error("--reps and --threads must be >= 1, --levels-after >= 0")
    return args


def make_context(fhe, log_n, depth):
    """Bootstrappable context at ring 2^log_n; returns (context, security name actually used)."""
    for security in (fhe.HEStd_128_classic, fhe.HEStd_NotSet):
        params = fhe.CCParamsCKKSRNS()
        params.SetSecretKeyDist(fhe.UNIFORM_TERNARY)
        params.SetSecurityLevel(security)
        params.SetRingDim(1 << log_n)
        params.SetBatchSize(1 << (log_n - 1))
        params.SetScalingTechnique(fhe.FLEXIBLEAUTO)
        params.SetScalingModSize(SCALE_BITS)
        params.SetFirstModSize(FIRST_MOD_BITS)
        params.SetKeySwitchTechnique(fhe.HYBRID)
        params.SetMultiplicativeDepth(depth)
        try:
            cc = fhe.GenCryptoContext(params)
        except Exception as err:  # OpenFHE raises a plain RuntimeError on a too-large modulus
            print(f"note: 2^{log_n}, depth {depth} refused at {security}: {err}", file=sys.stderr)
            continue
        for feature in (fhe.PKE, fhe.KEYSWITCH, fhe.LEVELEDSHE, fhe.ADVANCEDSHE, fhe.FHE):
            cc.Enable(feature)
        return cc, str(security).split(".")[-1]
    raise RuntimeError(f"OpenFHE refused ring 2^{log_n} at depth {depth} even with HEStd_NotSet")


def main():
    args = parse_args()
    os.environ["OMP_NUM_THREADS"] = str(args.threads)  # must precede the import of openfhe
    import numpy as np
    import openfhe as fhe

    slots = 1 << (args.log_n - 1)
    depth = args.levels_after + fhe.CryptoContext.GetBootstrapDepth(LEVEL_BUDGET, fhe.UNIFORM_TERNARY)
    cc, security = make_context(fhe, args.log_n, depth)
    if security != "HEStd_128_classic":
        print(f"note: 2^{args.log_n} bootstrapping measured with {security}", file=sys.stderr)
    cc.EvalBootstrapSetup(LEVEL_BUDGET, [0, 0], slots)
    keys = cc.KeyGen()
    cc.EvalMultKeyGen(keys.secretKey)
    cc.EvalBootstrapKeyGen(keys.secretKey, slots)

    values = np.random.default_rng(1).uniform(-1.0, 1.0, slots)
    plaintext = cc.MakeCKKSPackedPlaintext(values, 1, depth - 1, None, slots)
    ct = cc.Encrypt(keys.publicKey, plaintext)

    times, cpu_times, errors = [], [], []
    for rep in range(args.reps + 1):  # call 0 is the warm-up
        start, start_cpu = time.perf_counter(), time.process_time()
        refreshed = cc.EvalBootstrap(ct)
        if rep > 0:
            times.append((time.perf_counter() - start) * 1e3)
            cpu_times.append((time.process_time() - start_cpu) * 1e3)
        decrypted = cc.Decrypt(keys.secretKey, refreshed)
        decrypted.SetLength(slots)
        errors.append(np.mean(np.abs(np.array(decrypted.GetRealPackedValue()) - values)))
    # FLEXIBLEAUTO leaves the output unrescaled: a noise-scale degree of 2 costs one more level.
    levels_left = depth - refreshed.GetLevel() - (refreshed.GetNoiseScaleDeg() - 1)

    row = {"op": "bootstrap", "log_n": args.log_n, "levels": levels_left, "threads": args.threads,
           "openfhe_ms": round(statistics.median(times), 1),
           # Process CPU time of the median call: on a loaded machine, close to the unloaded
           # single-thread wall time (fhec's rows carry the same figure as ours_cpu_ms).
           "openfhe_cpu_ms": round(statistics.median(cpu_times), 1),
           "precision_bits": round(-math.log2(float(np.mean(errors))), 2),
           "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}
    if args.json:
        print(json.dumps([row]))
        return
    print(f"OpenFHE EvalBootstrap, 2^{args.log_n} ring, {slots} slots, {security}, "
          f"depth {depth}, {args.threads} thread(s), median of {args.reps}")
    for key, value in row.items():
        print(f"  {key:<15} {value}")


if __name__ == "__main__":
    main()
