"""COP Studio's browser dashboard (viser): ``cop-app serve``.

* :mod:`~cop_app.app.server`: ``serve()`` and ``build_app()``, the layout, the drawing threads;
* :mod:`~cop_app.app.access`: who may connect (Host/Origin/token) and which client values are accepted;
* :mod:`~cop_app.app.panels`: one ``populate_*_panel`` function per GUI folder, one module each;
* :mod:`~cop_app.app.scene`: the 3-D view (trajectories, tube, λ_min colour, the quadrotor);
* :mod:`~cop_app.app.controller`: the user's actions and where job results go (store, state);
* :mod:`~cop_app.app.jobs`: the worker pool with coalescing, cancel, progress and crash recovery;
* :mod:`~cop_app.app.workers`: the functions the workers run;
* :mod:`~cop_app.app.messages`: what they emit (typed messages) and the trajectory payload;
* :mod:`~cop_app.app.state`: the server-wide state shared by every browser tab.

Latency with a headless browser: ``scripts/measure_dashboard.py``.
"""
