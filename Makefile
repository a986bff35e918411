# Two entry points: `make demo` and `make test`. Both create and reuse .venv.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export OPENBLAS_NUM_THREADS ?= 1
export OMP_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1
export AMENT_PREFIX_PATH := $(abspath $(VENV))$(if $(AMENT_PREFIX_PATH),:$(AMENT_PREFIX_PATH))
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export MPLBACKEND ?= Agg

.PHONY: demo test venv clean models

venv: $(STAMP)

$(STAMP): requirements.txt setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q pip==26.3
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadfile -q test

demo: $(STAMP)
	$(PY) -m contact_deform.demo --out demo_out

# The shipped fields (contact_deform/models/<scene>_<collider>.pt), from scratch: FEM samples
# into data/full/ (resumable), then training. About 3.5 h (measured, shared machine; one core, two
# for the generations with --jobs 2). Each .pt has its
# commands beside it (.cmd.txt). GEN_<name> are the generator flags each model was made with.
# jelly + sphere: one rotation (a sphere has no orientation in its contact frame), 192 locations
# (held out 0.438; 48 locations x 2 rotations: 0.520 on the same held-out set; twice these
# samples, as 6 depths or 384 locations, gained nothing: docs/STATUS.md, session 13);
# the stiffness-oblique projector and 3 hidden layers of 128 (0.350 on that held-out set;
# 0.372 with 2 layers; session 14)
TRAIN_jelly_sphere := --shared-handles --val-by location --loss projected --projection nullspace_stiffness --depth-input --lr 0.003 --reach-max 0.07 --width 128 --layers 3
GEN_jelly_sphere := --scene jelly --collider sphere --configurations 5 --locations 192 --rotations 1 --depths 3 --jobs 2
GEN_jelly_star := --scene jelly --collider star --configurations 5 --locations 16 --rotations 2 --depths 3
# duck + sphere: 240 contact locations on one configuration (a location whose handles saw no
# training contact is what the held-out samples test; at the same FEM budget, 3 x 40 gave
# 0.856 held out, 1 x 120 0.802; 240 locations: 0.699 against 0.720 from 120 on one spread
# held-out set), the shared first-layer block, validation by location; the stiffness-oblique
# projector and width 128 (0.596 on that set; session 14); the contact direction as an input
# (0.586, seed 1 0.562, against 0.596 and 0.601 without; session 15); 4 configurations x 240 locations
# (1,908 samples; the first configuration is the rest state, as before) and 200 epochs: seeds 0 / 1 / 2
# score 0.572 / 0.554 / 0.538 held out (one configuration: 0.585 / 0.561); seed 2 has the best
# validation error of the three (0.620 against 0.641 / 0.636; session 18); the point's geometry
# as an input (field/geometry.py): at width 128 seeds 0 / 1 / 2 / 3 score 0.541 / 0.511 / 0.502 /
# 0.511 (validation 0.592 / 0.581 / 0.575 / 0.594), at width 192 seed 2 scores 0.490 (validation
# 0.569, the best; session 19)
TRAIN_duck_sphere := --shared-handles --val-by location --frame translation --loss projected --projection nullspace_stiffness --depth-input --direction-input --geometry-input --lr 0.003 --reach-max 0.04 --epochs 200 --width 192 --seed 2
GEN_duck_sphere := --scene duck --collider sphere --configurations 4 --locations 240 --rotations 1 --depths 2 --jobs 2
# duck + fingertip: the capsule's orientation matters, so 4 rotations at each contact location on
# one configuration, the duck + sphere's inputs and projector, and a reach of 60 mm: the capsule's
# tip is 28 mm from its origin, and 40 mm leaves 0.24 of the targets' norm beyond the field
# (60 mm: 0.11); 3 hidden layers (the best validation error on the coarse targets: 0.824; 2
# layers: 0.840). The targets are solved on the mesh refined once within 30 mm of the contact
# (--refine-radius 0.03: an 8 mm capsule on 8.5 mm surface edges is one or two nodes of the
# simulation mesh), 4 times the cost of a coarse solve, so only a prefix of the plan (frictionless,
# the first 60 of its 240 locations, --limit 480, 55 min of FEM on two jobs; run again, it would
# solve the next 480): held out 0.742 against refined targets, where 1,907 coarse samples scored 0.815 against coarse
# ones (the same held-out states; docs/STATUS.md, sessions 21 and 22). Three times the data did
# not help: the first 180 locations (--limit 1440 from empty, 1,371 converged) gave 0.755 / 0.787
# (seeds 2 / 0), and twice the steps per epoch 0.775 (docs/STATUS.md, session 23). The field's
# frame is --frame auto's "axis" for a capsule (features.axis_frame; session 26): on these 480
# samples 0.723 / 0.684 held out (seeds 2 / 0; in the collider frame 0.742 / 0.775). Frictionless
# targets are not a function of the pose (0.5 mm apart, presses differ by up to 1.1 of their
# size: sessions 24, 25); with Coulomb friction mu = 0.5, pressed in 2 mm steps, they are
# (0.02 to 0.14), and the field learns them better: the first 240 samples (30 locations) score
# 0.642 / 0.647 held out (seeds 2 / 0) against frictional targets of the same held-out states,
# where the 480 frictionless ones scored 0.723 / 0.684 against frictionless targets (session 26).
# Seed 2: the better validation error (0.679 against 0.704)
TRAIN_duck_fingertip := --shared-handles --val-by location --loss projected --projection nullspace_stiffness --depth-input --direction-input --geometry-input --lr 0.003 --epochs 200 --width 192 --layers 3 --seed 2 --reach-max 0.06
GEN_duck_fingertip := --scene duck --collider fingertip --configurations 1 --locations 240 --rotations 4 --depths 2 --refine-radius 0.03 --press-step 0.002 --friction 0.5 --limit 240 --jobs 2
TRAIN_hand_cube := --outlier-ratio 3
GEN_hand_cube := --scene hand --collider cube --configurations 1 --locations 40 --rotations 2 --depths 3
TRAIN_hand_sphere := --outlier-ratio 3 --reach-max 0.04
GEN_hand_sphere := --scene hand --collider sphere --configurations 1 --locations 40 --rotations 1 --depths 3
MODELS := jelly_sphere jelly_star duck_sphere duck_fingertip hand_cube hand_sphere

models: $(STAMP)
	$(foreach m,$(MODELS),$(VENV)/bin/contact-deform-generate $(GEN_$(m)) --out data/full/$(m) && \
	  $(VENV)/bin/contact-deform-train --data data/full/$(m) --out contact_deform/models/$(m).pt $(TRAIN_$(m)) --no-progress && \
	  { echo '# made by `make models` (Makefile), from the repository root; the data in data/full/ is not shipped'; \
	    echo "contact-deform-generate $(GEN_$(m)) --out data/full/$(m)"; \
	    cat contact_deform/models/$(m).pt.cmd.txt; } > contact_deform/models/$(m).cmd.tmp && \
	  mv contact_deform/models/$(m).cmd.tmp contact_deform/models/$(m).pt.cmd.txt &&) true

clean:
	rm -rf build install log demo_out
