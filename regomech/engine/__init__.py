"""How LIGGGHTS is driven: typed deck values, the deck protocol's markers, rendering, engine settings and the supervised run."""
