# The gaittools study, one stage per arrow of DESIGN.md. Paths come from params.yaml (data.*).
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
