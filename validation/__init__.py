"""Cross-checks of lgs-mi: an independent torch reference renderer, comparisons of forward values and gradients
with the Dr.Jit renderer, and central finite differences in float64 (``lgs-mi validate renderer``)."""
