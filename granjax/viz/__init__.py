"""Plots of packings, force chains, φ/Z maps, RVE studies and grain templates (capability X4).

Object-oriented matplotlib on the Agg canvas: no pyplot, no backend change, no
import-time side effects. X4 is a row of docs/capabilities.md.
"""

from granjax.viz.plots import plot_force_chains, plot_map, plot_packing, plot_rve_study, plot_templates

__all__ = ["plot_force_chains", "plot_map", "plot_packing", "plot_rve_study", "plot_templates"]
