"""Tune the cost weights Q, R, F by gradient through the iLQR design and the closed loop (optax).

Run: python examples/tune_weights.py [--steps 10] [--duration 10] [--ts 0.05] [--out tune_example]
Each step solves the designs, flies them on perturbed plants, and takes the
gradient of the closed-loop objective with respect to the log-weights by the
implicit function theorem at the iLQR optimum (docs/tuning.md).
"""

import argparse
import dataclasses

import jax

jax.config.update("jax_enable_x64", True)

from duhsls_jax import tuning  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10, help="optimiser steps")
    parser.add_argument("--duration", type=float, default=10.0, help="horizon of every scenario, s")
    parser.add_argument("--ts", type=float, default=0.05, help="sampling time, s")
    parser.add_argument("--scenarios", default="hover,tracking1,tracking2")
    parser.add_argument("--quick", action="store_true",
                        help="the small held-out set of `tuning.QUICK` (no wind cases): a smoke run")
    parser.add_argument("--out", default="tune_example")
    args = parser.parse_args(argv)

    base = tuning.QUICK if args.quick else tuning.TuningConfig()
    config = dataclasses.replace(base, steps=args.steps, duration=args.duration, ts=args.ts,
                                 scenarios=tuple(args.scenarios.split(",")))
    result = tuning.run_tuning(config, args.out, progress=lambda event: print(f"  {event.message}"))
    total = result["heldout"]["total"]
    print(f"held-out objective: paper weights {total['paper']:.6g}, tuned {total['tuned']:.6g}")
    print("tuned Q diagonal:", [f"{q:.3g}" for q in result["weights"]["Q"]])
    print(f"files in {args.out}/: tuning.json, summary.md, objective.png")


if __name__ == "__main__":
    main()
