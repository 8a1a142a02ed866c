"""Visual speech synthesis from text by triphone concatenation (design paper section 4).

align (phone HMMs, forced alignment in the word boundaries) -> inventory (every
phone in context with its frames' parameters) -> timing (text or a timing file to
timed phones) -> synth (unit selection, B-spline resampling, windowed overlap-add)
-> video / params; synth_eval measures it on held-out sentences.
"""
