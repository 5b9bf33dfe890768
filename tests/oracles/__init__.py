"""Reference implementations the tests compare production code against (never imported by the package).

Each oracle is the computation written the plain way (numpy vectors and matrices, ``np.linalg.solve``),
kept here after the production code was rewritten in a faster form: ``control_array`` (the control law
on arrays), ``plant_numpy`` (the plant's substep on the pure functions of the plant's dynamics).
"""
