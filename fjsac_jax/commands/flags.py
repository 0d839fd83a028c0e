"""The flags the command-line tools share: the path, the arm, the loop, stiffness lists, CPU devices.

Each ``add_*`` puts a flag group on a parser; each parser turns its text into the library's values,
raising ``ValueError`` that names the flag (the tools answer it with one line and exit code 2).
"""

from __future__ import annotations

from ..options import loop_from_args as loop_from_args
from ..options import parse_k_list as parse_k_list
from ..options import parse_k_range as parse_k_range
from ..options import parse_sigmas as parse_sigmas
from ..options import plant_from_option as plant_from_option
from ..paths import REVERSED


def add_loop_options(parser, seed: bool = True, hold: bool = False) -> None:
    """The realistic-loop flags of every CLI (``--noise``, ``--disturbance``, ``--torque-limit``, ...).

    ``seed=False`` for a tool that has its own ``--seed`` (it then seeds the loop's draws too);
    ``hold=True`` adds ``--hold-command`` (the reference model sees the path at the control instants).
    """
    g = parser.add_argument_group("the realistic loop (default: the ideal loop of SPEC §6; docs/loop.md)")
    g.add_argument("--noise", metavar="pos=S,vel=S,motor_vel=S",
                   help="white Gaussian measurement noise: σ on the end-effector position [m] and velocity [m/s] "
                   "and on the motor velocities [rad/s] (any of the three; the others 0)")
    g.add_argument("--disturbance", metavar="S:TAU",
                   help="random joint torques of σ S [N·m], each draw held TAU seconds (e.g. 0.5:0.05)")
    g.add_argument("--torque-limit", metavar="L or L1,L2", help="the motors clip |τ_i| at L_i [N·m]")
    g.add_argument("--control-rate", type=float, metavar="HZ",
                   help="the controller runs at HZ with a zero-order hold (1/HZ a whole number of dt; default every "
                   "step)")
    g.add_argument("--delay", type=int, default=0, metavar="N", help="measurement delay in control periods")
    if hold:
        g.add_argument("--hold-command", action="store_true",
                       help="the reference model gets the path at the control instants only, held over the period, "
                       "as the exported controller (fjsac-export) on the arm does (default: at every step)")
    if seed:
        g.add_argument("--seed", type=int, default=0,
                       help="seed of the random draws (loop noise and disturbance, a --log's noise; default 0)")


def add_plant_option(parser) -> None:
    """``--plant FILE.json`` for a command-line tool."""
    parser.add_argument("--plant", default=None, metavar="FILE.json",
                        help="your arm: a JSON object with any of link_lengths, link_masses, motor_inertias, "
                        "stiffness (a number or a list of 2) and payload_mass, and the transmission's "
                        "stiffness_cubic, joint_damping, link_viscous, motor_viscous, motor_coulomb and "
                        "coulomb_velocity (SPEC §1b); missing fields keep the SPEC §1 values (6.3 m rods of 1 kg, "
                        "0.1 kg·m² motors, 500 N·m/rad, no payload, no losses); the stiffness ranges and --uncertain "
                        "vary this arm")


_PATH_HELP = ("the paper's square (counter-clockwise), a circle of radius 6 m at the square's speed, random:SEED (a "
              "random polyline of the square's family: 3-5 corners of 20-160 degrees over 60 s, at the square's "
              "speed, 4-10.5 m from the base, scaled to another arm's reach), or a CSV file with a header t,x,y "
              "(waypoints joined by straight segments, times from 0 strictly increasing, inside the arm's reach); "
              f"append {REVERSED} to run any of them backwards (square{REVERSED} is the square clockwise)")


def add_path_option(parser, *, multiple: bool = False, default: str | list[str] = "square") -> None:
    """``--path square|circle|FILE.csv[:reversed]`` for a command-line tool (repeatable with ``multiple``)."""
    metavar = f"square|circle|random:SEED|FILE.csv[{REVERSED}]"
    if multiple:
        parser.add_argument("--path", action="append", default=None, metavar=metavar,
                            help=f"desired path to tune on, repeatable (several paths are tuned for at once; "
                            f"default: {' '.join(default) if isinstance(default, list) else default}): {_PATH_HELP}")
    else:
        parser.add_argument("--path", default=default, metavar=metavar, help=f"desired path: {_PATH_HELP} "
                            "(default square)")


def add_cpu_devices_option(parser) -> None:
    """``--cpu-devices N``: CPU devices to shard batches over (0 = one per core, the default)."""
    parser.add_argument("--cpu-devices", type=int, default=0, metavar="N",
                        help="expose N CPU devices so batches shard over the cores (default 0: one per core; "
                        "1 turns sharding off)")
