"""NavWM: a unified navigation world model for foresight-driven planning.

Pipeline layout (each stage only imports the ones before it):

    navwm.scenes   procedural trimesh worlds with semantic classes and textures
    navwm.render   pinhole ray-cast renderer (RGB, metric depth, semantics)
    navwm.robot    unicycle robot and collision-free route driving
    navwm.data     GNM-format writer/reader, benchmark generation, torch Dataset
    navwm.model    VAE, Mamba backbone, heads, CDiT world model (paper section 3)
"""

__version__ = "0.1.0"
