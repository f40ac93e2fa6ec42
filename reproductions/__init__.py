"""Reproductions of the thesis' experiments behind ``tvf bench`` (installed with tvf).

Each module runs one suite on maps, planner and controllers only: it imports nothing from ``server`` (the service
layer) and nothing from ``bench`` (the timing scripts, not installed); tests/test_layers.py checks both.  What a
suite needs from the service layer is passed in as a parameter: ``progress(label, fraction)`` (``tvf bench``
passes :func:`server.commands.progress.suite_progress`'s hook), the scenario planner of the refinement suite
(``plan_scenario``) and the formation suite's planned-leaders hook (``planned_hook``); ``server/experiments``
binds those for the suites that plan (:mod:`server.experiments.formation`, :mod:`server.experiments.refine`).

Suites: :mod:`.ch3` (Chapter 3 SMC / TSMC), :mod:`.apf` (Chapter 4, Table 4.1), :mod:`.formation` (Chapters
5–6 closed loop), :mod:`.refine` (GP vs refined leader trajectories), :mod:`.planner_suite` (planner success
and time on generated and real-map problems, :mod:`.planner_problems`).  The registry of ``tvf bench`` suites
is :data:`server.commands.bench.SUITES`.
"""
