"""What every stage shares, numpy and scipy only (and clarabel in :mod:`.conic`): the status enum,
the options idiom, graph checks, the view-graph type, SO(3) helpers, error measures, and the one
Clarabel entry point for cone programs."""
