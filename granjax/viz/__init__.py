"""Plots of packings (2D and 3D), force chains, φ/Z maps, RVE studies, grain templates and the
studies' figures (capability X4).

Object-oriented matplotlib on the Agg canvas: no pyplot, no backend change, no
import-time side effects. X4 is a row of docs/capabilities.md.
"""

from granjax.viz.figures import (plot_latent_grid, plot_phi_z_maps, plot_phi_z_vs_aspect_ratio, plot_quality_vs_d,
                                 plot_rca_grid, plot_reconstructions, plot_success_rate)
from granjax.viz.plots import plot_force_chains, plot_map, plot_packing, plot_rve_study, plot_templates
from granjax.viz.plots3d import plot_packing_3d

__all__ = ["plot_force_chains", "plot_latent_grid", "plot_map", "plot_packing", "plot_packing_3d",
           "plot_phi_z_maps", "plot_phi_z_vs_aspect_ratio", "plot_quality_vs_d", "plot_rca_grid",
           "plot_reconstructions", "plot_rve_study", "plot_success_rate", "plot_templates"]
