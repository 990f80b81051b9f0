# gaittools study parameters. Every stage reads its own section; `dvc exp run -S key=value` changes one.
seed: 20261213

data:
  source: synthetic          # synthetic: ingest the simulated cohort; real: ingest your own files in data/raw/
  synthetic:                 # written by the simulate stage
    nonan: data/synthetic/nonan
    exo: data/synthetic/exo
    truth: data/synthetic/truth
  real:                      # drop GaitPrint CSVs and exoskeleton logs here (docs/formats.md)
    nonan: data/raw/nonan
    exo: data/raw/exo
  interim_nonan: data/interim/nonan.parquet
  interim_exo: data/interim/exo.parquet

# The synthetic cohort (gaittools.simulate). Owned by the simulator; see gaittools/simulate.
simulate:
  n_healthy: 25

ingest:
  nonan:                        # gaittools.ingest.nonan (GaitPrint CSVs → data/interim/nonan.parquet)
    side: right                 # instrumented thigh
    source_rate_hz: 200         # declared rate of the CSVs; the time column must match it
    target_rate_hz: 100
    lowpass_hz: 10.0            # 4th-order Butterworth before decimation
    lowpass_order: 4
    filter: zero_phase          # zero_phase (sosfiltfilt, offline corpus, keeps timing vs HS labels) | causal (~40 ms delay)
    time_tolerance: 0.1         # max deviation of one time step from 1/rate, fraction of a step (larger = gap / wrong rate)
    max_nan_run: 5              # missing samples per run that are interpolated (200 Hz); a longer run is an error
    turn_threshold_deg: 2.5     # walker's heading change over one cycle (from the heel trajectory) above which it turns
    turn_neighbours: 0          # cycles on each side of a turning cycle excluded too
    heel_lead_strides: 0.25     # the heel lands ~1/4 stride ahead of the body: centres the heading change on the cycle
    heel_horizontal_axes: [x, y]  # heel-trajectory axes spanning the floor
    split:                      # participants of each pre-training split (GaitPrint ids); others are ignored
      train: [S001, S002, S003, S004, S005, S006, S007, S008, S009, S010, S011, S012, S013, S014, S015]
      val: [S016, S017, S018, S019, S020]
      test: [S021, S022, S023, S024, S025]
  exo:                          # gaittools.ingest.exo (exoskeleton logs → data/interim/exo.parquet)
    rate_hz: 100                # declared logger rate; t_ms must step by 10 ms
    target_rate_hz: 100         # = rate_hz: logs are not resampled
    time_tolerance: 0.1
    max_nan_run: 3              # missing samples per run that are interpolated; a longer run is an error
    trials_per_condition: 5     # T1..T5 named by each condition of the order (absent ones are missing trials)
    fsr_on_counts: 800          # heel FSR hysteresis: loaded at >= on, unloaded at <= off (ADC counts)
    fsr_off_counts: 600
    refractory_s: 0.4           # minimum time between heel strikes
    hs_timing: crossing         # crossing (interpolated on-threshold crossing) | onset (rise leaves the baseline) | sample
    onset_sigma: 5.0            # onset timing only: level = unloaded baseline + 5 noise SD,
    onset_max_s: 0.15           #   searched back at most 0.15 s from the on crossing
    trim_first: 1               # steady state: always drop the first / last cycle of a trial,
    trim_last: 1
    trim_extra: 1               # ... and up to 1 more at each end whose duration deviates from the
    trim_extra_deviation: 0.15  #     trial's median by more than 15 %

# Heel-strike detection from a predicted phase and event matching (gaittools.metrics).
# Keys are the keyword arguments of gaittools.metrics.evaluate_predictions; the defaults are
# justified in gaittools/metrics/_events.py.
metrics:
  hs_slope_threshold_per_s: 20.0   # cycles/s: a reset drops >= 0.2 cycle per 10 ms sample (true resets ~100/s)
  hs_min_amplitude: 0.5            # cycles: a drop > 0.5 is a forward wrap through tau = 0, less is a backward move
  hs_refractory_s: 0.4             # s: > wrap jitter and the 80 ms tolerance, < shortest stride (~0.73 s)
  hs_tolerance_s: 0.08             # s: one-to-one match window of the paper (80 ms)
  timing_min_f1: 0.5               # participant timing error counts only when its F1 >= 0.5 (paper)

# Functional IMU alignment (gaittools.align).
align:
  nominal_flexion_axis:        # device axis pointing to the participant's right on a RIGHT-thigh device;
    nonan: [0.0, 1.0, 0.0]     # a left-side device is turned by a half-turn about superior (sign flips)
    exo: [0.0, 1.0, 0.0]
  min_pitch_corr: 0.5          # |corr(w.p, dpitch/dt)| from which the pitch sign check is conclusive
  on_sign_disagreement: error  # error | warn (keep the side rule) when a conclusive pitch check disagrees
  reference:                   # GaitPrint has no static trial: quasi-static mid-stance samples stand in
    split: train
    pitch_max_deg: 5.0         # thigh near vertical
    gyro_max_rad_s: 2.5        # slow stance crossing (~1 rad/s), not the swing crossing (4-6 rad/s)
    min_samples: 50            # per participant

# Causal windows and normalization (gaittools.windows).
windows:
  length: 120

# Architectures (gaittools.models): one block per architecture.
models:                        # build_model(arch, **models[arch]); parameter counts in the comments
  lstm:                        # 54,147 parameters
    hidden_size: 64
    num_layers: 2
    fc_hidden: [32]            # head: Linear(64,32)-ReLU-Linear(32,3), the LoRA targets
    dropout: 0.1
  tcn:                         # 37,571 parameters, receptive field 1 + 2*(5-1)*(1+2+4+7) = 113 samples
    channels: 32
    kernel_size: 5
    dilations: [1, 2, 4, 7]
    dropout: 0.1
  transformer:                 # 18,179 parameters, 30 tokens of 4 samples
    d_model: 32
    n_heads: 4
    n_layers: 2
    d_ff: 64
    patch: 4
    dropout: 0.1

# Pre-training on healthy gait (gaittools.pretrain).
pretrain:
  archs:
    - lstm
    - tcn
    - transformer

# Stage 1 calibration on the first walking trial (gaittools.stage1).
stage1:
  method: lwf                  # lwf (L_task + lambda L_distill, frozen pre-trained teacher) | ft (L_task)
  lr: 1.0e-4                   # Adam, fixed
  lwf_lambda: 0.1
  epochs: [30]                 # epoch counts kept from ONE run (nested); personalize uses the largest
  batch_size: 64               # windows per step (all windows of the trial, stride 1, seeded order)
  dropout: true                # student in train() mode; teacher and L_ref in eval() mode
  grid:                        # the paper's LOSO candidates (one training per (lr, lambda), epochs nested)
    lr: [5.0e-5, 1.0e-4, 2.0e-4]
    lwf_lambda: [0.1, 0.2, 0.4, 0.8]
    epochs: [5, 10, 20, 30, 40, 50, 75]

# Stage 2 prequential replay with LoRA (gaittools.stage2).
stage2:
  policy: conditional          # conditional (L_t >= gamma L_ref) | every_cycle | every_2_cycles
  gamma: 1.0
  lr: 1.0e-4                   # Adam over the LoRA parameters, persistent over the replay
  r: 16
  alpha: 32
  batch_size: 64               # windows per step of the one-epoch update (current + previous cycle)
  grid:                        # the paper's LOSO candidates
    lr: [5.0e-5, 1.0e-4, 2.0e-4]
    lora: [[4, 8], [8, 16], [16, 32]]   # (r, alpha)
    gamma: [1, 2, 3, 4]

# One new participant from raw logs (gaittools.personalize, `gaittools personalize`).
personalize:
  reference_alignment: data/processed/alignment.json   # reference basis B_ref; absent file: canonical frame
  num_threads: 1
  pitch:                       # gaittools.pitch.trustworthy_pitch, in the aligned frame
    min_correlation: 0.8       # corr(dpitch/dt, gyr_y) on the calibration trial below which the logged pitch is replaced
    time_constant_s: 1.0       # complementary-filter crossover
