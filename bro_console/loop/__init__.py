"""The dissection loop (Algorithm 1): step machine, approval gates and the records each step leaves."""
