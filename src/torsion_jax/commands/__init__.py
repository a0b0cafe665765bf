"""The command layer: one module per `torsion-jax` sub-command, each with `run_<command>(args) -> str`.

A command parses its options (beyond argparse's), calls the library, writes its outputs atomically and returns the
text to print; bad input is an `InputError`, which `cli.main` turns into one sentence and exit status 2. The
computation stays in the library modules; only this layer and `cli` may import the report layer (matplotlib).
"""
