"""The LOSO study (issue 11): candidate grids, sequential leave-one-subject-out selection, ablation
variants, a content-addressed cache of finished runs and local / Ray executors.

- :mod:`~gaittools.study.grid`: candidates and variants from params.yaml;
- :mod:`~gaittools.study.loso`: fold selection, pure functions of result tables;
- :mod:`~gaittools.study.runs`: one run = a pure function of (inputs, key);
- :mod:`~gaittools.study.cache`: finished runs by content hash (data/cache/study, not a DVC out);
- :mod:`~gaittools.study.executor`: in-process, process pool (``study.n_jobs``) or Ray;
- :mod:`~gaittools.study.engine`: :func:`run_study`, the three phases of one architecture;
- :mod:`~gaittools.study.outputs`: results.json, cycles.parquet and the main variant's run folders.
"""
