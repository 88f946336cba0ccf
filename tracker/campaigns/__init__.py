"""Monte Carlo campaigns: the sweep (plan, journal, executors; ``sweep``), its statistics
(``stats``) and its report (``report``)."""
