"""The perceptual equivalence test (design paper section 5.1): movies, a web test, reports."""
