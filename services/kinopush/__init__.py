"""kinopush: humanoid loco-manipulation co-simulation (pose NLP + MPC over Zenoh).

The package's static root is ``services/kinopush``. The language-neutral contract and data live
at the repository's top level - ``protocol/`` (manifest, wire docs), ``models/`` (the MJCF),
``fmu/`` (FMU sources) and ``scenarios/`` - and reach the package through ``share/`` (symlinks in
the source tree, real files in a built wheel), so an installed package finds them too.
"""
from pathlib import Path

#: the project's data shipped with the package: share/{protocol,models,fmu,scenarios}
SHARE_DIR = Path(__file__).resolve().parent / "share"
