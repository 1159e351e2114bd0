"""Closed-loop experiments: ``eamp run`` (one episode) and ``eamp bench exp2/exp3``.

Modules: :mod:`methods` (RDA/PCS/OCP/EAMP as configuration), :mod:`stack` (one namespaced
stack of processes), :mod:`episode` (run and record one episode), :mod:`trace` (the JSONL
trace), :mod:`plots` (figures), :mod:`bench` (parallel, resumable experiment runs) with
:mod:`results` (its result files, and which resume), :mod:`pool` (its worker processes) and
:mod:`tables` (its tables, pure).
Nothing heavy is imported here, so ``eamp --help`` stays fast.
"""
