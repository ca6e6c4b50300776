"""Readers for each raw format, and the resampling of their streams onto one time base.

Every reader returns `Stream`s on seconds (float64) with values in SI units, and refuses a broken input
with an `IngestError` that names the file, the stream and what is wrong.
"""
