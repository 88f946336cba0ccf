"""Studies built from runs: ideal-vs-physics comparison (``compare``), Borenstein's
UMBmark calibration (``umbmark``) and the seed thesis's figures (``reproduce``)."""
