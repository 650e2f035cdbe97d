"""Trajectory-log viewer: reads fe3lite MCAP logs and serves them with viser, or plots them.

``python -m viewer runs/<name>/eval.mcap`` (see ``viewer/__main__.py``). This package reads
files only and never imports the simulator (``fe3lite``) or Taichi, so it starts fast and
runs on machines without either.
"""
