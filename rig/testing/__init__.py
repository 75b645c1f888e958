"""The simulated rig as a testing API, for the project's tests and for labs' own.

Install the package and pytest loads :mod:`rig.testing.plugin` (entry point ``rig`` in the
``pytest11`` group): the fixtures ``sim_rig``, ``sim_rig_factory`` and ``recorded_session``
run the real ``rig daemon`` on the simulated rig. The helpers behind them, usable without
pytest, are :mod:`rig.testing.cli` (the real command line) and :mod:`rig.testing.sim_rig`
(a daemon on the simulated rig). See docs/testing.md.
"""
