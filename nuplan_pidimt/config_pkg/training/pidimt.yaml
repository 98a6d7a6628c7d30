# `pidimt train`: train Pi-DiMT on `pidimt cache` outputs (see nuplan_pidimt/training/trainer.py).
# Every key maps onto nuplan_pidimt.training.train_config.TrainConfig (unknown keys are errors).
#
#   pidimt train output_dir=runs/small data.train_cache=cache/train data.val_cache=cache/val
#   pidimt train output_dir=runs/small data.train_cache=... resume=true          # continue a run
#   torchrun --nproc_per_node=8 -m nuplan_pidimt.training.train output_dir=... model_preset=base
hydra:
  run:
    dir: ${output_dir}
  output_subdir: hydra          # resolved config copies go to <output_dir>/hydra
  job:
    name: pidimt_train
    chdir: false

output_dir: ???
model_preset: small             # base | small | ablation presets (nuplan_pidimt.config.PRESETS)
model_overrides: null           # nested ModelConfig fields, e.g. "model_overrides={decoder_depth: 6}"
residual_scale_depth: null      # null -> preset's; true scales deeper residual branches (paper IV, (d))

data:
  train_cache: ???              # `pidimt cache` output of the training split, or a list of them trained on as
                                # their union (same feature config): data.train_cache=[/cache/a,/cache/b]
  val_cache: null               # ... of the validation split (null -> no validation)
  batch_size: 32                # per process; global batch = batch_size * WORLD_SIZE
  num_workers: 0                # DataLoader worker processes
  preload: false                # true: read all shards into RAM (small caches)
  norm_stats_max_shards: 64     # several train caches: normalisation statistics pooled over at most this many
                                # shards, evenly spaced (null -> every shard: exact)

optim:
  weight_decay: 0.01
  betas: [0.9, 0.999]
  eps: 1.0e-08
  grad_clip_norm: 5.0           # gradient-norm clipping (paper IV, (c)); <= 0 disables

schedule:
  lr: 5.0e-04                   # peak lr at depth_ref (Diffusion Planner: AdamW 5e-4)
  schedule: cosine              # cosine | constant (Diffusion Planner's)
  warmup_steps: 500             # linear warm-up at depth_ref
  min_lr_ratio: 0.05            # cosine floor / peak
  depth_ref: 3                  # decoder depth with no lr / warm-up rescaling (paper's base)
  depth_lr_power: 0.5           # lr * (depth_ref / depth) ** power for deeper models (paper IV, (a))
  depth_warmup: true            # warm-up * depth / depth_ref for deeper models (paper IV, (b))

augment:                        # Diffusion Planner's ego-state perturbation + quintic refit
  enabled: true
  probability: 0.5
  min_speed_mps: 2.0            # [m/s] only moving egos are perturbed
  x_range_m: 0.0                # [m] half-widths of uniform perturbations
  y_range_m: 0.75               # [m]
  yaw_range_rad: 0.35           # [rad]
  vx_range_mps: 1.0             # [m/s]
  vy_range_mps: 0.5             # [m/s]
  ax_range_mps2: 0.2            # [m/s^2]
  ay_range_mps2: 0.1            # [m/s^2]
  refit_horizon_s: 2.0          # [s] first part of the ego future refitted with a quintic
  future_dt_s: 0.1              # [s] overwritten with the feature config's future_dt_s
  approach_probability: 0.0     # slow / stopped egos placed behind their stop with more speed (0 = off;
                                # nuplan_pidimt/training/augment.py)
  approach_speed_min_mps: 0.5   # [m/s] extra forward speed of an approach, uniform in [min, max]
  approach_speed_max_mps: 2.5   # [m/s]
  obstacle_probability: 0.0     # moving egos meet a car standing on their logged path, future re-timed to stop
                                # behind it (0 = off; nuplan_pidimt/training/obstacle.py)
  obstacle_decel_min_mps2: 1.0  # [m/s^2] braking of the re-timed future, uniform in [min, max]
  obstacle_decel_max_mps2: 3.5  # [m/s^2]
  obstacle_gap_min_m: 1.5       # [m] ego front to the car's rear at standstill, uniform in [min, max]
  obstacle_gap_max_m: 3.0       # [m]
  obstacle_length_m: 4.8        # [m]
  obstacle_width_m: 2.0         # [m]
  obstacle_brake_ramp_s: 0.0    # [s] the braking ramps up over this time (jerk = decel / ramp; 0 = a step)
  obstacle_min_speed_mps: 2.0   # [m/s] egos from this speed meet the car (0: stopped egos too, which hold)
  obstacle_min_stop_m: 1.0      # [m] samples whose stop distance is shorter are left alone
  obstacle_logged_lead: false   # a standing logged lead in the corridor is the obstacle (obstacle.py step 4)

ema_decay: 0.999
epochs: 10
max_steps: null                 # overrides epochs when set
max_wall_s: null                # [s] stop with a checkpoint after this; resume=true continues
log_every: 10                   # [steps]
ckpt_every: 500                 # [steps]; also at the end
keep_checkpoints: 3
val_every_epochs: 1
val_max_batches: 20             # null -> the whole validation split
val_batch_size: null
val_sample_steps: 10            # DPM-Solver++ steps for the ADE / FDE plans
val_temperature: null           # null -> the planner's default (nuplan_pidimt.config.DEFAULT_TEMPERATURE)
val_seed: 1234
seed: 0
device: auto                    # auto | cpu | cuda
amp: auto                       # auto (bf16 or fp16 on GPU, off on CPU) | off | bf16 | fp16
num_threads: null               # torch CPU threads
resume: false                   # continue from <output_dir>/checkpoints/last.pt
resume_from: null               # ... or from this checkpoint file
init_from: null                 # new run initialised from these weights
progress_bar: true
tensorboard: true
