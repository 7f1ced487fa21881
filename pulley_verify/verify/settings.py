"""Defaults of `verify` (the library's and the CLI's), in a module that imports nothing heavy."""

#: Default sub-samples between consecutive recorded states posed in the collision check.
SUBSAMPLES = 5
#: m, default distance beyond which a body's clearance is not computed exactly (reported as "farther than this").
MAX_DISTANCE = 0.5
#: Largest step defect (inf norm of the state difference over one interval) a consistent run may show.
STEP_DEFECT_TOLERANCE = 1e-6
