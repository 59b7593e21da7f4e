"""Numerical core: vehicle model, controller, Bézier trajectories, flight envelope, observability and the compiled closed loop. Imports no NLopt, Viser, SQLite or threads."""
