"""Log readers: DataFlash, ULog, tlog, generic CSV, RTKLIB -> ``LogData`` (see model.py)."""
