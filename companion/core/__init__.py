"""The deterministic core between the filter and its drivers (``companion run``, ``sim``,
``replay``): the ``Pipeline`` (samples in time order -> filter -> states) and the
``Initializer`` (when and how the filter starts)."""
