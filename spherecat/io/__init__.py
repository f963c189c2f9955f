"""File input and output: atomic writes (``atomic``, standard library only), image files
(``images``: PNG through OpenCV, EXR through Mitsuba) and the up-front checks of a
command's outputs (``outputs``)."""
