"""Planning layer: Tchebycheff utilities, the NLopt optimiser and the COP pipeline."""
