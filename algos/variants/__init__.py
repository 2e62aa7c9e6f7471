"""This suite's research variants of the papers' algorithms, each composed onto the paper's rule and
step from a module of its own, so that the paper's path reads as the paper (``crpo_projected``)."""
