"""Helpers shared by several test files (plain functions, constants and stand-ins; fixtures live in
``tests/conftest.py``). No test file imports another test file: what two of them share lives here.

* ``sampling``: the tiny configuration, stand-in network and batch of the ``sample_plans`` tests.
* ``ego``: nuPlan's Pacifica box, a batch with the ego alone and a cone ahead (collision and speed-profile tests).
* ``roads``: hand-made straight roads as ``MapLane`` (route-frame and carriageway tests).
* ``synth``: the digest of what the generator wrote, and a hand-built straight road with its world and vehicles.
* ``town_checks``: the validity checks of a generated town, collected by each test module that imports them
  with its own ``town`` fixture (the default towns' and every world family's).
"""
