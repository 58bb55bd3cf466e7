"""`duhsls simulate`: the open-loop response from Table 4 under constant hover thrust (Figure 5's setting)."""

from __future__ import annotations

import io

from .common import OK, add_horizon, add_plant, default_of, horizon, output_folder, positive, say

OPEN_LOOP_DURATION = 3.0  # s: the open-loop hover tumbles within about 4 s


def add_parser(sub) -> None:
    from ..model.simulation import simulate

    sim = sub.add_parser("simulate", help="open-loop response from Table 4 under hover thrust")
    add_horizon(sim, OPEN_LOOP_DURATION, "simulated time (the open-loop hover tumbles within about 4 s)",
                ts=default_of(simulate, "dt"))
    add_plant(sim, default_of(simulate, "method"))
    sim.add_argument("--format", choices=("csv", "npz"), default="csv", help="(default %(default)s)")
    sim.add_argument("--chunk-s", type=positive, default=1.0,
                     help="simulated in chunks of this, s (default %(default)s)")
    sim.add_argument("--out", required=True)
    sim.set_defaults(func=run)


def run(args, progress) -> int:
    import jax.numpy as jnp
    import numpy as np

    from ..model.dynamics import hover_control
    from ..model.geometry import ANGLES, STATE_NAMES
    from ..model.params import Params
    from ..model.simulation import simulate, zero_order_hold_policy
    from ..studies import plotting, scenarios
    from ..studies.files import save_npz, write_text
    from ..studies.progress import notify
    from ..validation import check_memory

    params = Params(m3=args.payload)
    steps = horizon(args)
    # The whole run is kept for the file: (steps + 1) x 15 numbers, twice while it is written.
    check_memory(f"--duration {args.duration} s at --ts {args.ts} s ({steps} steps)",
                 2 * 8 * 15 * (steps + 1), args.memory_limit_gb)
    out = output_folder(args.out)
    u = hover_control(params)
    chunk = max(1, int(round(min(args.chunk_s / args.ts, steps))))  # --chunk-s / --ts may overflow
    states, state, done = [scenarios.table4_state()[None]], scenarios.table4_state(), 0
    while done < steps:
        n = min(chunk, steps - done)
        run_ = simulate(zero_order_hold_policy(jnp.tile(u, (n, 1))), state, params, steps=n, dt=args.ts,
                        method=args.integrator, memory_limit_gb=args.memory_limit_gb)
        states.append(run_.states[1:])
        state, done = run_.states[-1], done + n
        notify(progress, "simulate", done, steps, "step", f"{done * args.ts:.2f} s")
        if not bool(jnp.all(jnp.isfinite(state))):
            say("simulate: the state is no longer finite; stopping")
            break
    states = np.asarray(jnp.concatenate(states))
    times = args.ts * np.arange(states.shape[0])
    if args.format == "npz":
        save_npz(out / "simulation.npz", times=times, states=states, control=np.asarray(u))
    else:
        buffer = io.StringIO()
        header = "t," + ",".join(STATE_NAMES)
        np.savetxt(buffer, np.column_stack([times, states]), delimiter=",", header=header, comments="")
        write_text(out / "simulation.csv", buffer.getvalue())
    plotting.open_loop_figure(times, states, out / "open_loop.png")
    finite = np.all(np.isfinite(states))
    max_angle = float(np.degrees(np.max(np.abs(states[:, ANGLES])))) if finite else float("nan")
    say(f"wrote {out}/simulation.{args.format} and {out}/open_loop.png; largest angle {max_angle:.1f} deg "
        "(open-loop hover is unstable: the helicopters tumble within about 4 s)")
    return OK
