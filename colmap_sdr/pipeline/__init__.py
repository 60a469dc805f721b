"""The mapper on top of the stages: options and presets, the mapper as a sequence of stage
functions, ``reconstruct`` from images, and the run report."""
