"""`tvf maps list` and `tvf maps show NAME --plot out.png`.

``--plot`` is checked before the scenario is loaded (a folder, a missing folder — created — or an unwritable
place); parsing and drawing show progress on stderr (server.commands.progress); the command ends by listing
the file it wrote.  Exit codes: 0 ok, 2 bad input or output path.
"""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("maps", help="list and draw the bundled scenarios")
    s = p.add_subparsers(dest="maps_cmd", metavar="ACTION")
    s.required = True
    ls = s.add_parser("list", help="list the bundled scenarios")
    ls.set_defaults(func=_list)
    sh = s.add_parser("show", help="describe a scenario (bundled name or path) and optionally draw it")
    sh.add_argument("scenario", help="bundled scenario name or path to a scenario YAML")
    sh.add_argument("--plot", metavar="PNG", help="write a figure of map, obstacles, starts and goals")
    sh.add_argument("--sdf", action="store_true", help="draw the signed distance field as a heat map")
    sh.set_defaults(func=_show)


def _list(args) -> int:
    from maps.scenario import list_scenarios, load_scenario

    for name in list_scenarios():
        sc = load_scenario(name)
        first = sc.description.strip().split(". ")[0].rstrip(".")
        first = first if len(first) <= 72 else first[:71] + "…"
        print(f"{name:22s} {len(sc.agents)} agents  {first}")
    return 0


def _show(args) -> int:
    from ._common import FIGURE_SUFFIXES, check_output_path, load_scenario_arg, report_written, writing

    plot = check_output_path(args.plot, "--plot", suffixes=FIGURE_SUFFIXES) if args.plot is not None else None
    sc = load_scenario_arg(args.scenario)
    x0, y0, x1, y1 = sc.world.bounds
    print(f"{sc.name}: {sc.description.strip()}")
    print(f"  world: [{x0}, {y0}] .. [{x1}, {y1}] m, {len(sc.world.primitives)} primitives"
          f"{', occupancy grid ' + 'x'.join(map(str, sc.world.grid.shape)) if sc.world.grid is not None else ''},"
          f" resolution {sc.resolution} m")
    for a in sc.agents:
        print(f"  {a.id:6s} {a.type:9s} start ({a.start[0]:.2f}, {a.start[1]:.2f}, {a.start[2]:.2f})"
              f" v_max {a.v_max} m/s, radius {a.radius} m")
    if sc.goals:
        print("  goals: " + ", ".join(f"({g[0]:.2f}, {g[1]:.2f})" for g in sc.goals))
    if plot is not None:
        from server.plots import plot_scenario

        from .progress import busy

        with writing(plot, "--plot"), busy(f"drawing {plot}{' with the signed distance field' if args.sdf else ''}",
                                           delay_s=0.0):
            plot_scenario(sc, plot, show_sdf=args.sdf)
        report_written([plot])
    return 0
