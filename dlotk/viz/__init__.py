"""Viewers for logged episodes: the rerun replay (:mod:`dlotk.viz.replay`) and its layout."""
