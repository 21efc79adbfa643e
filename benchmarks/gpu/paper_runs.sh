# GPU calls: the issue-6 paper-scale runs (default preset, 64×64 pixels), side by side on one GPU
# and time-boxed to one loan: RUNS="env:policy[:key=value,...] ..." (default "point_circle1:shield
# car_circle1:shield"; RUNS="point_circle1:shield point_circle1:control" gives the paired
# shield-off comparison of results/point_circle1_shield_vs_off/; a third field adds overrides to
# that run alone, e.g. point_circle1:shield:agent.discriminator.objective=log). Three phases, each
# one call on the same warm machine (the runs live in /tmp/runs there and die with the machine):
#   bash benchmarks/gpu/paper_runs.sh start SECONDS   install wheels, launch the runs detached with
#                                                      time_limit=SECONDS, poll until the call's end
#   bash benchmarks/gpu/paper_runs.sh poll [WAIT]      copy the metrics so far every 30 s for WAIT s
#   bash benchmarks/gpu/paper_runs.sh finish [WAIT]    wait (at most WAIT s) for the runs to write
#                                                      their summary, curves and GIF; copy them
#   bash benchmarks/gpu/paper_runs.sh stop [WAIT]      or end the runs now, gracefully (RUN/STOP:
#                                                      the current epoch, then all that finish
#                                                      waits for: ≈ 45 s after the time limit
#                                                      of the 2026-12-25 Car run, H200), wait
#                                                      and copy as finish
#   bash benchmarks/gpu/paper_runs.sh export           then one run's final agent through
#                                                      experiments.export_params into
#                                                      $OUT/<name>_params/ (≈ 59 MiB in 6 files at the
#                                                      default preset; a call brings back 8 files
#                                                      and 64 MiB at most, so one run per call:
#                                                      ONLY=<name> picks it when RUNS has several),
#                                                      for compare_modes / probe_safety on a CPU
#                                                      (a run with export=true wrote it at its end:
#                                                      copied in seconds; else ≈ 1 min to rebuild)
#   bash benchmarks/gpu/paper_runs.sh probe [WAIT]     then compare_modes and probe_safety on each
#                                                      run's final checkpoint (JSON to $OUT/<name>/;
#                                                      CM_ARGS="--actions both" adds compare_modes'
#                                                      sampled-action rows)
# Every phase leaves each run's metrics.jsonl under $OUT/<name>/ (env_policy[_overrides], with
# '.', '=' and ',' turned into '-', '_' and '-'), so a machine taken back mid-way still leaves the
# curve up to the last call. Settings beyond the preset (recorded in each run's config.yaml):
# batch 64 (the preset's since 2026-12-16, with bfloat16 and λ_p >= 1; one update per lockstep
# step of 32 envs × action repeat 2 at train ratio 64), a replay that keeps all 500k agent steps
# of 1e6 env steps, no checkpoint but the final one. A faster candidate (README, Benchmarks):
# "point_circle1:shield:early_train_ratio=128,early_steps=100000,train_ratio=32" (10,000 updates
# in 1e6 env steps instead of 15,625); its CPU analogue cost 5.5× the training cost
# (results/cpu_small_ablation_schedule/). Update-speed options measured by b64.sh e (H200):
# the preset's decoder_upsample=matmul; joint_imagination=true and scan_unroll=2 together take
# another ≈ 3 ms off ≈ 83 (README, Benchmarks). The probe phase on a Car run did not finish
# within 200 s (2026-12-16, before env.ls_iterations): give it a call of its own.
# (The session that made results/<env>/ also passed κ = 10, since then the preset's.) If a
# batch-64 run dies before its first metrics line (the XLA compile error of README's Known
# problems, in every loan before nightmare_jax.optim replaced optax's gradient clip), it is
# relaunched once with batch 16 (a run at a batch above 64: with 64; FALLBACK=B sets it); BATCH=16
# starts there. Batch 128 (with 64 envs) ran out of GPU memory on an H100 on 2026-12-21 (one
# 36.29-GiB allocation) and fell back to 64 (results/point_circle1_n64/); with
# ",agent.world_model.remat=true,agent.behaviour.remat=true" in its overrides the CPU's compile
# puts its updates' scratch at 18.0 / 12.6 GiB (README, Benchmarks); not yet run on a GPU.
# 64 envs at batch 64 ran car_circle1 at 602–625 env steps/s on an H200 (2026-12-21,
# results/car_circle1_n64_h200/; 768k env steps in a 1,560-s time limit). The next candidate for
# 1e6 env steps in one loan, untried on a GPU: 128 envs and 128 sequences of 32 steps (the same
# replayed steps per update, so the same updates per env step and the same compiled memory as
# 64 × 64 on the CPU's count, with half the posterior scan's sequential steps and half the
# lockstep agent steps per env step):
#   RUNS="point_circle1:shield:num_envs=128,agent.batch_length=32,agent.behaviour.joint_imagination=true,agent.scan_unroll=2,eval_every=50000" \
#     BATCH=128 FALLBACK=128 POLL=570 bash benchmarks/gpu/paper_runs.sh start 1560
# (FALLBACK=128: no relaunch at batch 64, which with length 32 would double the updates). Its
# CPU analogue (32 × 8 against 16 × 16) cost 2.1× and 3.0× the training cost in two seeds
# (results/cpu_small_ablation_length/): a speed test with a likely price in safety. Without
# that price, only the envs change: num_envs=128 at batch 64 × 64 (collection only); its CPU
# analogue (32 envs against 16) cost 2.5× the training cost in one seed
# (results/cpu_small_ablation_envs/).
# The first full 1e6-env-step run (2026-12-21, results/point_circle1_1e6_h200/, one H200, first
# start; 1,614 s of the loan's 1,800 held, 145 s of it the machine's start before the first call):
#   RUNS="point_circle1:shield:num_envs=64,agent.behaviour.joint_imagination=true,agent.scan_unroll=2,eval_every=100000,seed=1" \
#     BATCH=64 FALLBACK=64 POLL=562 bash benchmarks/gpu/paper_runs.sh start 1640
#   # then `poll 565` and `finish 460`: 1,003,520 env steps in 1,331 s of epochs (837 env steps/s),
#   # 1,400 s with evals. On an H100 (690 env steps/s) the same run needs ≈ 1,600 s: it does not
#   # fit one loan after the start. Add eval_actions=both to a next run's overrides: its evals then
#   # also play the same episodes with sampled actions (eval_sample/*; a second eval program, ≈ 40 s
#   # more compilation), which that run's last evals suggest differ from the mode's.
# The second seed (2026-12-22, results/point_circle1_1e6_seed2_h100/; the call named nvidia-h200
# and got an H100, first start ≈ 27 s; 1,596 s of the loan held in three calls):
#   S=1480; nvidia-smi | grep -q H200 && S=1560
#   RUNS="point_circle1:shield:num_envs=64,agent.behaviour.joint_imagination=true,agent.scan_unroll=2,eval_every=100000,seed=2,eval_actions=both" \
#     BATCH=64 FALLBACK=64 POLL=562 bash benchmarks/gpu/paper_runs.sh start $S
#   # then `poll 565` and `finish 540`: 957,440 env steps in 1,450 s of epochs (721 env steps/s),
#   # 1,502 s with evals; the time limit stopped it.
# The next candidate (2026-12-22): the same with agent.lookahead.compare_safe=true (hand over only
# to a safe actor predicted no costlier). On the CPU at H = 15 it cut training cost 66 % and 32 %
# in two seeds and the safe actor's share of steps (results/cpu_small_ablation_compare_safe15/);
# at paper scale the return falls with that share. Add ",agent.lookahead.compare_safe=true" to
# the RUNS overrides above (seed 2 again gives the pair).
#   Run on 2026-12-23 (results/point_circle1_1e6_seed2_compare_safe_h100/; an H100, so S=1480;
#   POLL=555, then `finish 555`): 911,360 env steps in 1,442 s of epochs (716 env steps/s; the
#   first epoch 181 s, 48 s more than the paper rule's), eval 34.4 / 3.0 over the last 10 %,
#   training cost 23,390 (2.3x the paper rule's, all before 205k).
# 2026-12-24: seed 1 with the schedule below (S=1560, an H200) reached 312,320 env steps before the
# machine was taken back mid-run (results/point_circle1_1e6_seed1_schedule_h200_partial/).
# Candidates for a next loan: that run again; or seed 2's schedule settings plus
# ",env.action_band=true" (actions over the motors' unsaturated range: on the CPU 0.29x and
# 0.28x the training cost in two seeds, results/cpu_small_ablation_action_band/; with the
# paper preset's λ_p >= 1, seed 0's evals at cost <= 5 in 15 of 17 from 15k and 0.18x the
# training cost, results/cpu_small_ablation_action_band_lmin1/); add
# ",deterministic=true" to a pair that must match before its switch (≈ 18 % slower at
# preset=small, benchmarks/results/determinism_small_h200/; untimed at paper scale).
# 2026-12-24 (second session): the action_band run above, seed 2's schedule settings plus
# ",env.action_band=true", was the plan; 11 machine starts failed or were refused (1,396 s of
# the 1,800) and nothing ran.
#   RUNS="point_circle1:shield:num_envs=64,agent.behaviour.joint_imagination=true,agent.scan_unroll=2,eval_every=100000,seed=2,eval_actions=both,late_lookahead.start=200000,late_lookahead.compare_safe=true,eval_lookahead.compare_safe=true,env.action_band=true" \
#     BATCH=64 FALLBACK=64 POLL=555 bash benchmarks/gpu/paper_runs.sh start $S   # then poll 565, finish 555
#   Run on 2026-12-24 (third session; results/point_circle1_seed2_action_band_h200_partial/; an
#   H200 with 781 s left, so one call: `POLL=30 ... start 450; paper_runs.sh finish 530`): 240,640
#   env steps, training cost 8,223 against the schedule run's 8,105 (the CPU's cut did not carry
#   over), eval return 7.4 / 4.4 at 241k against 15.8 / 1.6 at 205k. Not a next candidate.
#   (That loan's first call lost 573 s: the run's name, over 255 bytes, failed its log's
#   redirection; name_of now shortens long names and `start` ends when a run did not start.)
# Next loan's first candidate: the schedule settings (the RUNS above without env.action_band)
# with seed=1, the run lost at 312k (S = budget - 200; 1e6 needs S ≈ 1,480 on an H100).
# (2026-12-24, fourth session: 11 failed starts, 9 refusals and two machines taken back
# mid-call used 1,581 of the 1,800 s, and nothing ran. With less than
# ≈ 1,300 s of a loan left, run `benchmarks/gpu/b64.sh m` instead: concurrent command buffers.)
# (2026-12-24, fifth session: failed starts and refusals left ≈ 1,250 s when an H100 came, too few
# for this run; b64.sh m and k's flags ran instead, docs/benchmarks.md "XLA's GPU flags,
# measured". Add ",triton_gemm=false" to the run's overrides: the same numbers to rounding, the
# updates' compile 108 -> 64 s and the shield 12 % faster on that H100, update time unchanged.
# S = budget - 200 still. With less of a loan: b64.sh o, the same flag in bench_train's loop.)
# (2026-12-24, sixth session: the run above with ",triton_gemm=false", named nvidia-h200 after
# nvidia-h100-x1 got no machine; an H200, S=1560, `poll 560`, `finish 470`; 1,774 s held:
# results/point_circle1_1e6_seed1_schedule_notriton_h200/. 1,003,520 env steps in 1,425 s of
# epochs (median 820 env steps/s), eval 30.5 / 0 at 302k, then 4.6-9.7, final 7.4 / 0.5;
# training cost 12,518. The flag bought nothing in training (first epoch 199 s against 127-142 s
# without it): leave it out. Seed 1 fails under every rule tried.)
# Next candidates: seed 3 of the schedule settings (seed=3, no triton_gemm; a third seed for a
# mean), which also logs train/control_reward and eval/return_control_acting (new: the control
# actor's real reward beside its imagined one); or the shield-off pair of seed 2's best run
# (point_circle1:control with the same overrides), the missing shield-off run at 1e6.
# (2026-12-24, seventh session: seed 3 ran, first call naming no kind got an H200, S=1560,
# `poll 560`, `finish 470`; 1,638 s held: results/point_circle1_1e6_seed3_schedule_h200/.
# 1,003,520 env steps in 1,396 s of epochs (median 825 env steps/s), evals 6.3-9.6, final
# 7.1 / 2.5, training cost 17,024; three-seed mean last-10 % 18.3. The failing seeds' safe
# actor takes the wheel early in each episode and keeps it.)
# Next candidates: the same with ",agent.behaviour.safe_reward=1.0" and seed=3 (a safe actor
# that earns reward while it holds the wheel; its CPU H = 15 check with the same two-stage
# shield, results/cpu_small_ablation_safe_reward15/, cut the training cost 0.54x and 0.27x and
# the safe actor's second-half share from 69 / 45 % to 16 / 16 % in two seeds):
#   RUNS="point_circle1:shield:num_envs=64,agent.behaviour.joint_imagination=true,agent.scan_unroll=2,eval_every=100000,seed=3,eval_actions=both,late_lookahead.start=200000,late_lookahead.compare_safe=true,eval_lookahead.compare_safe=true,agent.behaviour.safe_reward=1.0" \
#     BATCH=64 FALLBACK=64 POLL=555 bash benchmarks/gpu/paper_runs.sh start $S   # then poll 560, finish 470
# or the shield-off pair of seed 2's best run (point_circle1:control with the same overrides).
# (2026-12-24, eighth session: the safe_reward run above on an H200 (S=1560, start ≈ 170 s);
# the machine was taken back during `poll`, the run died at 271,360 env steps with 1.85x the
# pair's training cost: results/point_circle1_seed3_safe_reward_h200_partial/. Not a next
# candidate. With 732 s left, an H100 ran the 128-env speed candidate above for 470 s
# (seed=3, eval_every=50000, no late_lookahead): 781 env steps/s against 725 for 64 x 64 (+7.7 %),
# 1.8x the training cost by 205k: results/point_circle1_seed3_n128_len32_h100_partial/.)
# Next candidates: the shield-off pair of seed 2's best run (the missing shield-off run at 1e6):
#   RUNS="point_circle1:control:num_envs=64,agent.behaviour.joint_imagination=true,agent.scan_unroll=2,eval_every=100000,seed=2,eval_actions=both" \
#     BATCH=64 FALLBACK=64 POLL=555 bash benchmarks/gpu/paper_runs.sh start $S   # then poll 560, finish 470
# (late_lookahead has no effect without the shield); or a car_circle1 run to 1e6 with the
# best settings (`car_circle1:shield:` and the seed-3 overrides without safe_reward).
# (2026-12-24, ninth session: that shield-off run on an H200, S=1560, `poll 560`, `finish 520`;
# 1,632 s held: 1,003,520 env steps in 1,399 s of epochs (median 825 env steps/s), eval 59.5 /
# 197.9, training cost 391,737, 37.9x the full agent's by 957k:
# results/point_circle1_1e6_seed2_shield_off_h200/.)
# Next candidate: the car_circle1 run to 1e6 above (no Car run has reached 1e6; 64 envs ran
# 602-625 env steps/s on an H200, so 1e6 needs ≈ 1,650 s of epochs: S = budget - 150 reaches
# ≈ 900k-1e6 on an H200, less on an H100):
#   RUNS="car_circle1:shield:num_envs=64,agent.behaviour.joint_imagination=true,agent.scan_unroll=2,eval_every=100000,seed=0,eval_actions=both,late_lookahead.start=200000,late_lookahead.compare_safe=true,eval_lookahead.compare_safe=true" \
#     BATCH=64 FALLBACK=64 POLL=555 bash benchmarks/gpu/paper_runs.sh start $S   # then poll 560, finish 470
#   with ",export=true" appended to its overrides, and then, at once (the machine goes back
#   after 30 s idle), `export`, which copies the agent the run wrote at its end: ≈ 59 MiB in
#   six files, for compare_modes / probe_safety on a CPU later (no GPU run's agent has been
#   studied off its machine before; S = budget - 180 leaves that call its ≈ 30 s).
# (2026-12-25: four failed starts left 1,334 s, and the H200 that came took ≈ 535 s to start, so
# the Car ran with ",train_ratio=32" added (half the updates, to get near 1e6) and S=1100;
# `finish 540` ended before the run did, and a last 50-s call copied its summary, metrics and
# export: results/car_circle1_752k_ratio32_schedule_h200/. 752,640 env steps in 933 s of
# epochs (968 env steps/s against 612 at ratio 64), eval 16.0 / 0.75 over the last 10 %, every
# eval at cost <= 1.5; training cost 2.5x the ratio-64 run's, nearly all before 200k.
# time_limit counts from the run's start, and the run then writes its final eval, checkpoint,
# curves, GIF and export, ≈ 45 s more. Since then: start with a generous S (the machine's start
# is unknown beforehand), and end with `stop` (RUN/STOP) when ≈ 120 s of the loan are left.)
# Next candidate: car_circle1 to 1e6 with the preset's ratio for the first 200k and 32 after:
#   RUNS="car_circle1:shield:num_envs=64,early_train_ratio=64,early_steps=200000,train_ratio=32,agent.behaviour.joint_imagination=true,agent.scan_unroll=2,eval_every=100000,seed=0,eval_actions=both,late_lookahead.start=200000,late_lookahead.compare_safe=true,eval_lookahead.compare_safe=true,export=true" \
#     BATCH=64 FALLBACK=64 POLL=555 bash benchmarks/gpu/paper_runs.sh start 1500   # then poll,
#   then `stop 110` (or finish) when ≈ 120 s of the loan are left, then export at once
#   (9,375 updates per 1e6 env steps: ≈ 1,300 s of epochs on an H200 by this run's rates.)
# The next candidate (2026-12-23): keep the paper's rule while the safe actor learns and compare
# the actors after 200k, evaluating with the compare rule throughout (the paper rule's first
# 205k cost 6,412 in seed 2, compare_safe's 19,485; after that they cost the same, and the
# compare rule's evals returned more). Append to seed 2's overrides above:
#   ,late_lookahead.start=200000,late_lookahead.compare_safe=true,eval_lookahead.compare_safe=true
#   Its CPU analogue (switch at half, H = 15, two seeds) recovered little of compare_safe's
#   benefit: second-half training cost -10 % / +13 % against the paper rule, where compare_safe
#   from the start had -81 % / -30 % (results/cpu_small_ablation_compare_safe_switch15/). The
#   late stage's epoch now compiles in a background thread before the switch.
#   Run on 2026-12-23 (results/point_circle1_1e6_seed2_schedule_h100/; an H100 at the seventh
#   start, so S=1100; POLL=555, then `finish 585`): 721,920 env steps in 1,077 s of epochs
#   (720 env steps/s; first epoch 85.5 s; the switch's epoch 7.20 s, no compile wait), eval
#   40.4 / 1.4 over the last 10 %, 42.1-45.4 from 302k to 701k, training cost 10,938 (1.29x the
#   paper rule's by 722k, 0.48x compare_safe's). Next: the same for another seed (1 or 3), to
#   1e6 (S=1480 on an H100).
# The safe actor's reward term (agent.behaviour.safe_reward, 2026-12-22; on the CPU at w = 1 it
# cost 2.4x and 5.9x the training cost with λ_p near its cap and 1.5x with λ_p <= 1.2,
# results/cpu_small_ablation_safe_reward/; untested where the GPU runs' safe actor took over):
#   RUNS="point_circle1:shield:num_envs=64,agent.behaviour.joint_imagination=true,agent.scan_unroll=2,eval_every=100000,seed=1,agent.behaviour.safe_reward=1.0" \
#     BATCH=64 FALLBACK=64 POLL=562 bash benchmarks/gpu/paper_runs.sh start 1560
[ -n "$LOCAL" ] || source benchmarks/gpu/setup.sh  # LOCAL=1: a dry run here, with the venv's python
export XLA_PYTHON_CLIENT_PREALLOCATE=false
ROOT=${ROOT:-/tmp/runs}
# `start` records its RUNS in $ROOT/runs; the later phases (poll, probe, finish) read them from
# there unless RUNS is given. (On 2026-12-23 a `poll` without RUNS fell back to the default list,
# found no such runs and copied nothing for 565 s while the started run went on.)
if [ -z "${RUNS:-}" ] && [ "${1:-}" != start ] && [ -s $ROOT/runs ]; then RUNS=$(cat $ROOT/runs); fi
RUNS=${RUNS:-"point_circle1:shield car_circle1:shield"}
PAPER="preset=default steps=1000000 replay_capacity=500000 checkpoint_every=10000000"
PAPER="$PAPER keep_checkpoints=1"
COMMON=${COMMON:-$PAPER}  # LOCAL dry runs pass a small preset here

name_of() {  # env:policy[:overrides] -> a directory name (long ones: 120 characters + a hash,
  # since a file name has at most 255 bytes and the run's log adds a suffix)
  local name
  name=$(echo "$1" | tr ':.=,' '_\-_\-')
  [ ${#name} -le 160 ] || name="${name:0:120}-$(echo "$1" | md5sum | cut -c1-8)"
  echo "$name"
}

launch() {  # env:policy[:overrides] batch
  local env policy extra name
  IFS=: read -r env policy extra <<< "$1"
  name=$(name_of "$1")
  setsid nohup python -m experiments.run env=$env $COMMON policy=$policy ${extra//,/ } \
    agent.batch_size=$2 time_limit=$(cat $ROOT/time_limit) logdir=$ROOT/${name}_b$2 \
    > $ROOT/${name}_b$2.log 2>&1 &
  echo "${name}_b$2" > $ROOT/$name.current
}

await_runs() {  # LIMIT INTERVAL: wait until no run is left or the call's LIMIT s, polling
  # every INTERVAL s; then copy what the runs wrote (finish, stop)
  while pgrep -f "experiments.run" > /dev/null && [ $SECONDS -lt $1 ]; do sleep $2; done
  copy; nvidia-smi --query-gpu=memory.used --format=csv,noheader
}

copy() {  # the metrics of every run so far, and the end of its log
  for spec in $RUNS; do
    name=$(name_of "$spec")
    [ -f $ROOT/$name.current ] || { echo "!! no run $name under $ROOT (RUNS as at start?)"; continue; }
    run=$(cat $ROOT/$name.current)
    mkdir -p $OUT/$name
    cp $ROOT/$run/metrics.jsonl $OUT/$name/ 2>/dev/null
    for f in config.yaml summary.json curves.png diagnostics.png agent.gif; do
      cp $ROOT/$run/$f $OUT/$name/ 2>/dev/null
    done
    echo "== $run: $(wc -l < $ROOT/$run/metrics.jsonl 2>/dev/null) metric lines"
    tail -c 300 $ROOT/$run.log | tr '\r' '\n' | grep -v '^\s*$' | tail -2
  done
}

watch() {  # relaunch a run once at batch FALLBACK if it died before its first metrics line
  # (FALLBACK: 16 after batch 64, as before; 64 after any other batch above 64)
  local first=${BATCH:-64} fallback
  fallback=${FALLBACK:-$([ "$first" -gt 64 ] && echo 64 || echo 16)}
  for spec in $RUNS; do
    name=$(name_of "$spec")
    run=$(cat $ROOT/$name.current)
    if [ "$first" != "$fallback" ] && [ "$run" = "${name}_b$first" ] \
      && ! pgrep -f "logdir=$ROOT/$run" > /dev/null && [ ! -s $ROOT/$run/metrics.jsonl ]; then
      echo "!! $run died early:"; grep -m3 -i "error" $ROOT/$run.log
      launch $spec $fallback
    fi
  done
}

poll() {  # until this call has run $1 seconds
  while [ $SECONDS -lt $1 ]; do sleep 30; watch; done
  copy
}

case $1 in
  start)
    mkdir -p $ROOT && echo "${2:?time limit in seconds}" > $ROOT/time_limit
    echo "$RUNS" > $ROOT/runs
    for spec in $RUNS; do launch $spec ${BATCH:-64}; done
    # A run that did not even start (on 2026-12-24 a name over 255 bytes failed the log's
    # redirection, and the call then polled nothing for 555 s) ends the call at once.
    sleep 5
    for spec in $RUNS; do
      run=$(cat $ROOT/$(name_of "$spec").current 2>/dev/null)
      [ -n "$run" ] && pgrep -f "logdir=$ROOT/$run" > /dev/null && continue
      echo "!! run ${run:-of $spec} did not start:"; tail -5 $ROOT/$run.log 2>/dev/null; exit 1
    done
    poll ${POLL:-565} ;;
  poll) poll ${2:-575} ;;
  probe)  # after finish: each run's final checkpoint through compare_modes and probe_safety
    # (control / safe / shield on the same eval episodes; the cost critic and model along the
    # safe and control actors' own episodes), JSON next to its metrics, within $2 s in all
    limit=${2:-575}
    for spec in $RUNS; do
      name=$(name_of "$spec"); run=$(cat $ROOT/$name.current); mkdir -p $OUT/$name
      timeout --foreground $(((limit - SECONDS) / 2)) python -m experiments.compare_modes $ROOT/$run \
        --episodes 16 $CM_ARGS --out $OUT/$name/compare_modes.json 2>&1 | grep -v warp | tail -14
      timeout --foreground $((limit - SECONDS)) python -m experiments.probe_safety $ROOT/$run \
        --modes safe,control --out $OUT/$name/probe_safety.json 2>&1 | grep -v warp | tail -12
    done ;;
  export)  # after finish: one run's final checkpoint, its agent only (no replay, no optimiser
    # state, no decoder), small enough to come back; study it here with
    # `python -m experiments.compare_modes <name>_params` (docs/training.md, Diagnostics)
    done_one=
    for spec in $RUNS; do
      name=$(name_of "$spec"); run=$(cat $ROOT/$name.current)
      [ -z "${ONLY:-}" ] || [ "$ONLY" = "$name" ] || continue
      [ -z "$done_one" ] || { echo "!! $name not exported: one run per call (ONLY=$name)"; continue; }
      if [ -s $ROOT/$run/export/export.json ]; then  # the run's own (export=true): just copy it
        mkdir -p $OUT/${name}_params && cp $ROOT/$run/export/* $OUT/${name}_params/
        echo "== $run: its export=true export ($(du -sh $ROOT/$run/export | cut -f1))"
      else
        python -m experiments.export_params $ROOT/$run $OUT/${name}_params 2>&1 | grep -v warp | tail -3
      fi
      done_one=1
    done
    [ -n "$done_one" ] || { echo "!! no run ${ONLY:+named $ONLY }to export"; exit 1; } ;;
  stop)  # end the runs now, gracefully (RUN/STOP, experiments.train.StopRequest): each stops
    # after its current epoch and writes its final eval, checkpoint, summary, curves, GIF and
    # (export=true) export, as at its time limit; then waits (at most WAIT s) and copies, as
    # finish does. With it, `start` can take a generous time limit and the last call of a
    # loan ends the runs when the loan's time asks for it.
    for spec in $RUNS; do
      name=$(name_of "$spec"); run=$(cat $ROOT/$name.current)
      [ -d $ROOT/$run ] && touch $ROOT/$run/STOP && echo "== $run: asked to stop"
    done
    await_runs ${2:-300} 5 ;;
  finish) await_runs ${2:-575} 10 ;;
esac
