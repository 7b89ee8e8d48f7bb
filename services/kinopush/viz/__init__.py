"""Seeing a run: plots (``kinopush plot``), video (``kinopush replay``), the live and replayed
3D view (``kinopush view``, Rerun) and the scene geometry they share. Optional dependencies
(the ``viz`` extra: matplotlib, imageio, rerun-sdk) are imported only where used."""
