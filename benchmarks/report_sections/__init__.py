"""The renderers of the generated benchmark blocks, one module per section
of benchmarks/RESULTS.md (and the summary blocks of docs/benchmarks.md).
Each `block_*` function takes a results file (as `report.load` reads it)
and returns the Markdown that goes between a block's markers; a measure
the file does not hold renders as `formatting.MISSING`. benchmarks/report.py
maps block names to them and rewrites the files.
"""
