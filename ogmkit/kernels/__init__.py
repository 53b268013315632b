"""Numba kernels behind :mod:`ogmkit.ground` and :mod:`ogmkit.occupancy`.

Each kernel has a plain NumPy twin in :mod:`ogmkit.reference`; the tests check that they
agree.  The kernels are compiled with ``cache=True`` on first use.

* :mod:`ogmkit.kernels.ground` -- polar binning and the radial ground segmentation;
* :mod:`ogmkit.kernels.prefilter` -- the sweep pre-filter;
* :mod:`ogmkit.kernels.raycast` -- the 2D inverse sensor model (ray traversal: counts, or the state only);
* :mod:`ogmkit.kernels.fusion` -- Dempster-Shafer / log-odds updates and the sub-cell warp.
"""
