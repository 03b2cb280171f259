# The training pipeline of the shipped checkpoints as a dependency graph (issue 12):
# `make -j2` runs any two stages whose inputs are ready, instead of the stages of both
# algorithms in lock step (the shorter one's core idled until the longer one ended). The
# recipe is scripts/train_policies.sh's, which runs this file; see that script's header.
#
#   make -f scripts/train_policies.mk configs RUNS=runs     # first: see `all` below
#   make -f scripts/train_policies.mk lane-a RUNS=runs & make -f scripts/train_policies.mk lane-b RUNS=runs
#   make -f scripts/train_policies.mk -j2 RUNS=runs          # or the whole graph as make orders it
#   make -f scripts/train_policies.mk -j2 RUNS=/tmp/smoke SMOKE=1   # every budget tiny
#
# SMOKE=1 keeps the graph and every command and shrinks the budgets, to check the graph
# end to end in minutes (tests/test_train_pipeline.py); its checkpoints mean nothing.
SWARMCTL ?= .venv/bin/swarmctl
PY ?= .venv/bin/python
RUNS ?= runs
SMOKE ?=

ifeq ($(SMOKE),)
FAN_EPISODES := 1100
FAN_STAGE2_EPISODES := 1000
TRI_EPISODES := 1400
FAN_ES_GENERATIONS := 108
TRI_ES_GENERATIONS := 60
V52_ES_GENERATIONS := 60
FAN_EVADERS_GENERATIONS := 4
FAN_EVADERS2_GENERATIONS := 20
V52_MEMORY_GENERATIONS := 72
TRI_MEMORY_GENERATIONS := 219
MEMORY_EXTRA := --population 16 --episodes 16
DISTILL_EXTRA :=
ES_POPULATION := 32
FAN_ES_EPISODES := 64
V52_ES_EPISODES := 32
# What every train run's config adds, and the ES runs' options, beyond the recipe: nothing.
TRAIN_EXTRA :=
ES_EXTRA :=
EVADERS_EXTRA :=
BC_STEPS_TRI := 1200
BC_UPDATES_TRI := 5000
BC_UPDATES_FAN2 := 3000
WARMUP_FAN2 := 2000
DAGGER := bc_env_steps = 1800\nbc_updates = 5000\ndagger_rounds = 4\ndagger_env_steps = 900\ndagger_updates = 3000\n
else
FAN_EPISODES := 4
FAN_STAGE2_EPISODES := 4
TRI_EPISODES := 4
FAN_ES_GENERATIONS := 1
TRI_ES_GENERATIONS := 1
V52_ES_GENERATIONS := 1
FAN_EVADERS_GENERATIONS := 1
FAN_EVADERS2_GENERATIONS := 1
V52_MEMORY_GENERATIONS := 1
TRI_MEMORY_GENERATIONS := 1
MEMORY_EXTRA := --population 2 --episodes 2
DISTILL_EXTRA := --rounds 1 --envs 2 --updates 3 --probe-episodes 2
ES_POPULATION := 2
FAN_ES_EPISODES := 2
V52_ES_EPISODES := 2
TRAIN_EXTRA := n_envs = 4\nprobe_episodes = 4\nbatch_size = 16\n
ES_EXTRA := --config $(RUNS)/es_smoke.toml
EVADERS_EXTRA := --population 2 --episodes 2
BC_STEPS_TRI := 20
BC_UPDATES_TRI := 5
BC_UPDATES_FAN2 := 5
WARMUP_FAN2 := 5
DAGGER := bc_env_steps = 20\nbc_updates = 5\ndagger_rounds = 1\ndagger_env_steps = 20\ndagger_updates = 5\ncritic_warmup_updates = 5\n
endif

R := $(RUNS)
BEST = $(1)/best.safetensors
TRAIN = $(SWARMCTL) train --scenario $(1) --algo $(2) --demo $(3) --episodes $(4) --seed $(5) --out $(6) --quiet
ES = $(SWARMCTL) finetune --scenario $(1) --init $(2) --out $(3) --quiet

.PHONY: all configs lane-a lane-b
# Every stage (`make -jN all`, train_policies.sh with JOBS=N). make -j runs a graph level
# by level: every chain's first stage, then every second stage..., so the longest chain
# (BRNN on 3v1-fan, five stages deep) ran last, its ES stage beside nothing at the end
# (timed end to end at 093df08: BENCHMARKS). On two cores train_policies.sh runs the two
# lanes below instead, each its own `make` (-j1: its stages in the order listed), each
# chain whole in one lane (a stage in the other lane's chain would be built twice).
# Timed end to end at 644b1ec with every stage of both algorithms, the memory stages
# included: 75.9 minutes, lane a ending at 54.3 and lane b at 75.9 (BENCHMARKS, session
# 26). By that run's chain walls (minutes: BRNN 3v1-fan 25.5, 5v2 33.3, 3v1-triangle 21.8;
# MADDPG 5v2 18.6, 3v1-triangle 20.8, 3v1-fan 10.3) and the distillation stages' walls of
# session 28 (BRNN 5v2 21.9, 3v1-triangle 15.3; MADDPG 8.7 and 7.4), the lanes are balanced
# at about 91.3 and 92.3 (MADDPG's 3v1-fan chain moved to lane a); not timed so.
all: lane-a lane-b
lane-a: $(call BEST,$(R)/brnn-3v1-fan-evaders2) $(call BEST,$(R)/maddpg-5v2-distill) $(call BEST,$(R)/maddpg-3v1-triangle-distill) $(call BEST,$(R)/maddpg-3v1-fan-es)
lane-b: $(call BEST,$(R)/brnn-5v2-distill) $(call BEST,$(R)/brnn-3v1-triangle-distill)
# Write the configs first (`make configs`): with -j2, while one that every chain reads is
# being written, make moved on to later goals (MADDPG's stage 1 took both job slots).

$(R)/.dir:
	mkdir -p $(R) && touch $@

# Configs of the stages (written, not kept in the tree: the values are the recipe above).
# Stage 1 of 3v1-fan flies the train defaults (plus TRAIN_EXTRA: nothing unless SMOKE).
$(R)/fan_stage1.toml: | $(R)/.dir
	printf '$(TRAIN_EXTRA)$(if $(SMOKE),bc_env_steps = 20\nbc_updates = 5\ncritic_warmup_updates = 5\n)' > $@
$(R)/es_smoke.toml: | $(R)/.dir
	printf 'probe_every = 1\nprobe_episodes = 4\n' > $@
$(R)/strong_bc.toml: | $(R)/.dir
	printf '$(TRAIN_EXTRA)bc_env_steps = $(BC_STEPS_TRI)\nbc_updates = $(BC_UPDATES_TRI)\n$(if $(SMOKE),critic_warmup_updates = 5\n)' > $@
$(R)/fan_stage2.toml: | $(R)/.dir
	printf '$(TRAIN_EXTRA)bc_updates = $(BC_UPDATES_FAN2)\nn_step = 10\nprobe_min_success = 0.97\ncritic_warmup_updates = $(WARMUP_FAN2)\nnoise_start = 0.1\nprobe_every_s = 40.0\n$(if $(SMOKE),bc_env_steps = 20\n)[reward]\ntrack_weight = 0.005\nr_far = 0.001\nr_mid = 0.003\nr_near = 0.01\ntime_cost_per_s = 0.1\n' > $@
$(R)/dagger.toml: | $(R)/.dir
	printf '$(TRAIN_EXTRA)$(DAGGER)' > $@

ES_CFG_DEP = $(if $(SMOKE),$(R)/es_smoke.toml)
configs: $(addprefix $(R)/,fan_stage1.toml strong_bc.toml fan_stage2.toml dagger.toml) $(ES_CFG_DEP)

# 3v1-fan, stage 1: pure pursuit demonstrations, seeds 0 and 1; the better probe goes on.
$(R)/%-3v1-fan/best.safetensors: $(R)/fan_stage1.toml
	$(call TRAIN,3v1-fan,$*,heuristic,$(FAN_EPISODES),0,$(R)/$*-3v1-fan) --config $< > $(R)/$*-3v1-fan.log 2>&1
$(R)/%-3v1-fan-s1/best.safetensors: $(R)/fan_stage1.toml
	$(call TRAIN,3v1-fan,$*,heuristic,$(FAN_EPISODES),1,$(R)/$*-3v1-fan-s1) --config $< > $(R)/$*-3v1-fan-s1.log 2>&1
$(R)/%-3v1-fan.pick: $(R)/%-3v1-fan/best.safetensors $(R)/%-3v1-fan-s1/best.safetensors
	$(PY) scripts/pick_run.py $(R)/$*-3v1-fan $(R)/$*-3v1-fan-s1 > $@
# Stage 2: the better stage-1 actor demonstrates; DDPG for a faster capture.
$(R)/%-3v1-fan-stage2/best.safetensors: $(R)/%-3v1-fan.pick $(R)/fan_stage2.toml
	$(call TRAIN,3v1-fan,$*,$$(cat $<)/best.safetensors,$(FAN_STAGE2_EPISODES),0,$(R)/$*-3v1-fan-stage2) --gamma 0.99 --config $(R)/fan_stage2.toml > $(R)/$*-3v1-fan-stage2.log 2>&1
# Stage 3: evolution strategies.
$(R)/%-3v1-fan-es/best.safetensors: $(R)/%-3v1-fan-stage2/best.safetensors $(ES_CFG_DEP)
	$(call ES,3v1-fan,$<,$(R)/$*-3v1-fan-es) --generations $(FAN_ES_GENERATIONS) --population $(ES_POPULATION) --episodes $(FAN_ES_EPISODES) --sigma 0.01 --lr 0.002 $(ES_EXTRA) > $(R)/$*-3v1-fan-es.log 2>&1
# Stage 4 (BRNN only): ES against scripted evaders, two runs (the second from the first's best).
$(R)/brnn-3v1-fan-evaders/best.safetensors: $(R)/brnn-3v1-fan-es/best.safetensors
	$(call ES,3v1-fan,$<,$(R)/brnn-3v1-fan-evaders) --config docs/training/brnn-3v1-fan-evaders-es.toml --generations $(FAN_EVADERS_GENERATIONS) --seed 21 $(EVADERS_EXTRA) > $(R)/brnn-3v1-fan-evaders.log 2>&1
$(R)/brnn-3v1-fan-evaders2/best.safetensors: $(R)/brnn-3v1-fan-evaders/best.safetensors
	$(call ES,3v1-fan,$<,$(R)/brnn-3v1-fan-evaders2) --config docs/training/brnn-3v1-fan-evaders2-es.toml --generations $(FAN_EVADERS2_GENERATIONS) --seed 22 $(EVADERS_EXTRA) > $(R)/brnn-3v1-fan-evaders2.log 2>&1

# 3v1-triangle: lead-pursuit demonstrations with a longer cloning phase, then ES.
$(R)/%-3v1-triangle/best.safetensors: $(R)/strong_bc.toml
	$(call TRAIN,3v1-triangle,$*,intercept,$(TRI_EPISODES),0,$(R)/$*-3v1-triangle) --config $< > $(R)/$*-3v1-triangle.log 2>&1
$(R)/%-3v1-triangle-es/best.safetensors: $(R)/%-3v1-triangle/best.safetensors $(ES_CFG_DEP)
	$(call ES,3v1-triangle,$<,$(R)/$*-3v1-triangle-es) --generations $(TRI_ES_GENERATIONS) --population $(ES_POPULATION) --episodes $(FAN_ES_EPISODES) --sigma 0.01 --lr 0.002 $(ES_EXTRA) > $(R)/$*-3v1-triangle-es.log 2>&1
# Then (issue 12): the velocity memory, as on 5v2 below, at this scenario's ES scale.
$(R)/%-3v1-triangle-memory/best.safetensors: $(R)/%-3v1-triangle-es/best.safetensors
	$(call ES,3v1-triangle,$<,$(R)/$*-3v1-triangle-memory) --config docs/training/brnn-3v1-triangle-memory-es.toml --generations $(TRI_MEMORY_GENERATIONS) --seed 44 --sigma 0.01 --lr 0.002 $(MEMORY_EXTRA) > $(R)/$*-3v1-triangle-memory.log 2>&1

# 5v2: cloning and DAgger rounds of lead pursuit (no DDPG), then ES.
$(R)/%-5v2-dagger/best.safetensors: $(R)/dagger.toml
	$(call TRAIN,5v2,$*,intercept,1,0,$(R)/$*-5v2-dagger) --config $< > $(R)/$*-5v2-dagger.log 2>&1
$(R)/%-5v2-es/best.safetensors: $(R)/%-5v2-dagger/best.safetensors $(ES_CFG_DEP)
	$(call ES,5v2,$<,$(R)/$*-5v2-es) --generations $(V52_ES_GENERATIONS) --population $(ES_POPULATION) --episodes $(V52_ES_EPISODES) --sigma 0.02 --lr 0.005 $(ES_EXTRA) > $(R)/$*-5v2-es.log 2>&1
# Then (issue 12): the evaders' velocity memory added to the observation (zero weights at
# the start) and ES against the threat and zigzag evaders, threat weighted 4. The config
# files are named for the BRNN, whose runs they were written for; MADDPG flies the same.
$(R)/%-5v2-memory/best.safetensors: $(R)/%-5v2-es/best.safetensors
	$(call ES,5v2,$<,$(R)/$*-5v2-memory) --config docs/training/brnn-5v2-memory-es.toml --generations $(V52_MEMORY_GENERATIONS) --seed 42 --sigma 0.02 --lr 0.005 $(MEMORY_EXTRA) > $(R)/$*-5v2-memory.log 2>&1

# Then (issue 12), on 5v2 and 3v1-triangle: DAgger from privileged teachers
# (policy/distill.py): the threat evader taught by the memory stage's actor itself
# (frozen), the zigzag evader by the course-reading scripted pursuer (policy/course.py),
# 32 rounds; both algorithms, the BRNN's configs (docs/training/brnn-<scenario>-distill.toml).
$(R)/%-3v1-triangle-distill/best.safetensors: $(R)/%-3v1-triangle-memory/best.safetensors
	$(SWARMCTL) distill --scenario 3v1-triangle --init $< --out $(R)/$*-3v1-triangle-distill --config docs/training/brnn-3v1-triangle-distill.toml --seed 0 --quiet $(DISTILL_EXTRA) > $(R)/$*-3v1-triangle-distill.log 2>&1
$(R)/%-5v2-distill/best.safetensors: $(R)/%-5v2-memory/best.safetensors
	$(SWARMCTL) distill --scenario 5v2 --init $< --out $(R)/$*-5v2-distill --config docs/training/brnn-5v2-distill.toml --seed 0 --quiet $(DISTILL_EXTRA) > $(R)/$*-5v2-distill.log 2>&1

# Keep every stage's result: they are the pipeline's products, not intermediates.
.SECONDARY:
