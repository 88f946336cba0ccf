"""The core: plain types (``state``), the scenario (``scenario``) and the loop (``runner``)."""
