"""The browser viewer behind ``python -m endosfm3d.view`` (:mod:`endosfm3d.view`).

:mod:`~endosfm3d.viewer.folders` reads reconstruction and training run folders (no viser
needed); :mod:`~endosfm3d.viewer.scene` draws them on a viser server.
"""
