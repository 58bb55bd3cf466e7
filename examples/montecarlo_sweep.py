"""A batched Monte Carlo payload sweep from Python: one iLQR design flown on perturbed plants, resumable.

Run: python examples/montecarlo_sweep.py [--masses 200,300,400] [--runs 8] [--duration 50] [--out mc_example]
The runs are vmapped and sharded over every JAX device; expose the CPU cores
as devices first, as here. A rerun into the same folder resumes.
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 2)  # before any JAX computation

from duhsls_jax.studies import montecarlo  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--masses", default="200,300,400", help="payload masses, kg")
    parser.add_argument("--runs", type=int, default=8, help="perturbed runs per mass")
    parser.add_argument("--duration", type=float, default=50.0, help="horizon, s")
    parser.add_argument("--ts", type=float, default=0.01, help="sampling time, s")
    parser.add_argument("--out", default="mc_example")
    args = parser.parse_args(argv)

    config = montecarlo.SweepConfig(masses=tuple(float(m) for m in args.masses.split(",")),
                                    runs_per_mass=args.runs, duration=args.duration, ts=args.ts)
    report = montecarlo.run_sweep(config, args.out, progress=lambda event: print(f"  {event.message}"))
    print(f"design: {report['design']['status']} after {report['design']['iterations']} iterations")
    print(montecarlo.table6_markdown(report, masses=config.masses))
    print(f"{config.num_runs} runs in {report['timing_s']['total']:.1f} s on {len(jax.devices())} devices; "
          f"files in {args.out}/")


if __name__ == "__main__":
    main()
