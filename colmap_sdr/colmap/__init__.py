"""Everything that talks to pycolmap: images to a database (features, matching, verification),
the database to a view graph, posed reconstructions with triangulation and bundle adjustment,
output folders and pycolmap's log."""
