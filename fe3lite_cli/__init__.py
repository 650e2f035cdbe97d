"""The ``fe3lite`` command: ``fe3lite train|evaluate|compare|sweep|tracks|view|serve|bench``.

Every subcommand parses its arguments before importing torch, TorchRL or Taichi, so ``--help``
answers at once. ``experiments/*.py`` are thin wrappers over the same code.
"""
