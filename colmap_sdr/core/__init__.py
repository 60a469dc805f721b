"""What every stage shares, numpy and scipy only: the status enum, the options idiom, graph
checks, the view-graph type, rotation helpers and error measures."""
