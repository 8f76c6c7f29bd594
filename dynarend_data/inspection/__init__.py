"""Look at the data: summaries, PNGs and a static HTML page (``dynarend inspect``)."""
