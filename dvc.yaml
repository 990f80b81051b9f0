# The gaittools study, one stage per step of docs/design.md. Paths come from params.yaml (data.*).
stages:
  simulate:
    cmd: python stages/simulate.py
    deps:
      - stages/simulate.py
      - gaittools/simulate
      - gaittools/conventions.py
    params:
      - seed
      - simulate
    outs:
      - ${data.synthetic.nonan}
      - ${data.synthetic.exo}
      - ${data.synthetic.truth}

  ingest_nonan:
    cmd: python stages/ingest_nonan.py
    deps:
      - stages/ingest_nonan.py
      - gaittools/io
      - gaittools/ingest
      - gaittools/conventions.py
      - ${data.synthetic.nonan}
      - ${data.real.nonan}
    params:
      - data.source
      - ingest.nonan
    outs:
      - ${data.interim_nonan}
    metrics:
      - metrics/ingest_nonan.json:
          cache: false
          persist: true               # a failed run leaves the committed file in place

  ingest_exo:
    cmd: python stages/ingest_exo.py
    deps:
      - stages/ingest_exo.py
      - gaittools/io
      - gaittools/ingest
      - gaittools/conventions.py
      - ${data.synthetic.exo}
      - ${data.real.exo}
    params:
      - data.source
      - ingest.exo
    outs:
      - ${data.interim_exo}
    metrics:
      - metrics/ingest_exo.json:
          cache: false
          persist: true               # a failed run leaves the committed file in place

  align:
    cmd: python stages/align.py
    deps:
      - stages/align.py
      - gaittools/align.py
      - gaittools/conventions.py
      - ${data.interim_nonan}
      - ${data.interim_exo}
    params:
      - align
      - personalize.pitch.min_correlation
    outs:
      - ${align.output}

  pretrain:
    matrix:
      arch: ${pretrain.archs}
    cmd: python stages/pretrain.py ${item.arch}
    deps:
      - stages/pretrain.py
      - gaittools/pretrain.py
      - gaittools/windows.py
      - gaittools/losses.py
      - gaittools/models
      - gaittools/metrics
      - gaittools/conventions.py
      - ${data.interim_nonan}
    params:
      - seed
      - windows
      - metrics
      - models.${item.arch}
      - pretrain
    outs:
      - ${pretrain.models_dir}/${item.arch}.pt
    metrics:
      - ${pretrain.metrics_dir}/${item.arch}.json:
          cache: false
          persist: true               # a failed run leaves the committed file in place
    plots:
      - ${pretrain.plots_dir}/pretrain_${item.arch}.csv:
          cache: false
          persist: true               # a failed run leaves the committed file in place
          x: epoch
          y: val_phase_loss

  baseline:
    cmd: python stages/baseline.py
    deps:
      - stages/baseline.py
      - gaittools/baseline.py
      - gaittools/align.py
      - gaittools/pitch.py
      - gaittools/personalize.py
      - gaittools/stage1.py
      - gaittools/pretrain.py
      - gaittools/windows.py
      - gaittools/models
      - gaittools/metrics
      - ${data.interim_exo}
      - ${align.output}
      - ${pretrain.models_dir}/lstm.pt
      - ${pretrain.models_dir}/tcn.pt
      - ${pretrain.models_dir}/transformer.pt
    params:
      - metrics
      - windows
      - baseline
    metrics:
      - ${baseline.output}:
          cache: false
          persist: true               # a failed run leaves the committed file in place

  # The LOSO study (issue 11): every candidate of stage1.grid / stage2.grid for every participant,
  # sequential LOSO selection, the ablation variants (study.variants). Finished runs are kept in
  # study.cache_dir (data/cache/study, git-ignored, NOT an out): an interrupted repro loses only the
  # runs in flight, and a params change that touches only the selection or the tables retrains nothing.
  study:
    matrix:
      arch: ${pretrain.archs}
    cmd: python stages/study.py ${item.arch}
    deps:
      - stages/study.py
      - gaittools/study
      - gaittools/personalize.py
      - gaittools/stage1.py
      - gaittools/stage2.py
      - gaittools/lora.py
      - gaittools/pitch.py
      - gaittools/align.py
      - gaittools/windows.py
      - gaittools/losses.py
      - gaittools/models
      - gaittools/metrics
      - gaittools/conventions.py
      - gaittools/_atomic.py
      - ${data.interim_exo}
      - ${align.output}
      - ${pretrain.models_dir}/${item.arch}.pt
    params:
      - seed
      - windows
      - metrics
      - stage1
      - stage2
      - personalize
      - study
    outs:
      - data/study/${item.arch}
      - data/runs/personalize/${item.arch}

  visualize:
    cmd: python stages/visualize.py
    deps:
      - stages/visualize.py
      - gaittools/viz.py
      - gaittools/_recording.py
      - gaittools/align.py
      - gaittools/metrics
      - gaittools/conventions.py
      - ${data.interim_exo}
      - ${align.output}
      - data/runs/personalize/${viz.arch}
    params:
      - viz
    outs:
      # data/viz/<participant>.rrd are not declared: rerun stamps each file with a wall-clock id, so
      # their bytes change run after run. The manifest (entities, views, a digest of the content
      # without rerun's ids) is byte-stable and stands for them in dvc.lock.
      - data/viz/manifest.json:
          cache: false

  figures:
    cmd: python stages/figures.py
    deps:
      - stages/figures.py
      - gaittools/figures.py
      # the per-cycle and per-participant tables of every architecture in pretrain.archs
      - ${figures.input_dir}/cycles_lstm.csv
      - ${figures.input_dir}/cycles_tcn.csv
      - ${figures.input_dir}/cycles_transformer.csv
      - ${figures.input_dir}/participants_lstm.csv
      - ${figures.input_dir}/participants_tcn.csv
      - ${figures.input_dir}/participants_transformer.csv
    params:
      - pretrain.archs
      - figures
    outs:
      - ${figures.output_dir}:
          cache: false

  report:
    cmd: python stages/report.py
    deps:
      - stages/report.py
      - gaittools/report.py
      # the metrics of every architecture in pretrain.archs
      - ${pretrain.metrics_dir}/lstm.json
      - ${pretrain.metrics_dir}/tcn.json
      - ${pretrain.metrics_dir}/transformer.json
      - ${baseline.output}
      - metrics/personalize/lstm.json
      - metrics/personalize/tcn.json
      - metrics/personalize/transformer.json
    params:
      - pretrain.archs
    metrics:
      - metrics/summary.json:
          cache: false
          persist: true               # a failed run leaves the committed file in place
    outs:
      - metrics/tables.md:
          cache: false
          persist: true               # a failed run leaves the committed file in place

  # Concurrent 100 Hz inference and Stage 2 adaptation (issue 12). Its figures are wall-clock times
  # of this machine: metrics/timing/<arch>.json and table.md are git-ignored and deliberately NOT
  # declared as outs/metrics (a cache: false out puts its md5 into dvc.lock, which would then change
  # on every run and leave `git status` dirty after `dvc repro -f`).
  timing:
    matrix:
      arch: ${pretrain.archs}
    cmd: python stages/timing.py ${item.arch}
    deps:
      - stages/timing.py
      - gaittools/runtime
      - gaittools/stage2.py
      - gaittools/lora.py
      - gaittools/losses.py
      - gaittools/pitch.py
      - gaittools/align.py
      - gaittools/models
      - gaittools/conventions.py
      - ${data.interim_exo}
      - ${align.output}
      - data/runs/personalize/${item.arch}
    params:
      - timing
      - pretrain.archs
