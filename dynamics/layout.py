"""Struct-of-arrays layout shared by the kernels and their Python wrappers.

An instrument of ``n`` bells is three float64 arrays, each row one quantity, each column one bell:

- ``params[P_*, bell]``: the mechanism, in SI units (m, kg, kg·m², rad, N, N/m, s);
- ``state[S_*, bell]``: the integrator's state plus the strike detector's memory;
- ``inputs[U_*, bell]``: what acts on the baton tip during one call to ``advance``.

Angles are measured from détente, positive in the playing direction (baton down, crank turning to
pull the clapper, clapper toward the bell). The clapper–crank cable is always taut, so the clapper
angle is ``rho * crank angle`` with ``rho = P_CRANK_CLAPPER_ARM / P_CLAPPER_CABLE_ARM``; the
state keeps the crank and the baton (two degrees of freedom), joined by the baton cable that can go
slack.

Strike events come out as two arrays of ``EVENT_CAPACITY``-bounded rows: ``events_i[k] = (bell,
flags, kind)`` and ``events_f[k] = (onset time s, impact velocity m/s, contact duration s)``. A
strike makes two: its impact (``KIND_IMPACT``, the moment the ball meets the bell: duration 0,
``FLAG_RESTING`` not yet known) and its end (``KIND_END``, when the ball leaves the bell or is
declared resting: the whole strike, its duration and flags).
"""

from __future__ import annotations

GRAVITY_M_S2 = 9.80665

# --- parameters -------------------------------------------------------------------------------
_PARAM_NAMES = (
    # baton: pivot at its back end, player's force at the tip
    "BATON_TIP_ARM",  # m, pivot to tip (where the player's force acts)
    "BATON_CABLE_ARM",  # m, pivot to the baton cable
    "BATON_INERTIA",  # kg·m², baton and cable rod about the pivot
    "BATON_MOMENT",  # kg·m, first mass moment (mass × centre-of-mass arm)
    "BATON_TILT",  # rad, centre of mass above horizontal at détente
    "BATON_FULL_STROKE",  # rad, baton angle where it meets the lower felt beam
    # crank
    "CRANK_BATON_ARM",  # m, crank corner to the baton cable
    "CRANK_CLAPPER_ARM",  # m, crank corner to the clapper cable
    "CRANK_INERTIA",  # kg·m²
    "CRANK_MOMENT",  # kg·m
    "CRANK_REST",  # rad, centre of mass from vertical at détente (playing direction +)
    # clapper
    "CLAPPER_CABLE_ARM",  # m, pivot to the clapper cable (bottom of the flight)
    "CLAPPER_BALL_ARM",  # m, pivot to the ball's striking point
    "CLAPPER_INERTIA",  # kg·m²
    "CLAPPER_MOMENT",  # kg·m
    "CLAPPER_REST",  # rad, clapper from vertical at détente, toward the bell +
    "CLAPPER_BELL",  # rad, clapper angle at which the ball meets the bell
    "CLAPPER_DAMPER",  # rad (<= 0), clapper angle at which the rubber damper engages
    # spring, acting along the clapper cable at CLAPPER_CABLE_ARM
    "SPRING_SENSE",  # +1 forward (pulls toward the bell), -1 return, 0 none
    "SPRING_PRELOAD",  # N at détente
    "SPRING_STIFFNESS",  # N/m of cable-point travel (forward: relaxes; return: stretches)
    # felt friction on the baton's guide rod, expressed at the tip
    "FRICTION_BREAKAWAY",  # N at détente
    "FRICTION_GROWTH",  # N per rad of baton displacement (the flexure presses harder)
    "VISCOUS",  # N·s/m at the tip
    # baton cable (unilateral: pulls only)
    "CABLE_STIFFNESS",  # N/m
    "CABLE_DAMPING",  # N·s/m while taut
    # contacts: Hunt–Crossley F = k d^n (1 + a d'), never pulling
    "UPPER_FELT_K",
    "UPPER_FELT_N",
    "UPPER_FELT_A",  # at the tip, détente beam
    "LOWER_FELT_K",
    "LOWER_FELT_N",
    "LOWER_FELT_A",  # at the tip, full-stroke beam
    "BELL_K",
    "BELL_N",
    "BELL_A",  # at the ball, bronze
    "DAMPER_K",
    "DAMPER_N",
    "DAMPER_A",  # at the clapper cable point, rubber
    # strike detector
    "RESTING_AFTER",  # s of unbroken bell contact after which the clapper counts as resting
)

# --- state ------------------------------------------------------------------------------------
_STATE_NAMES = (
    "CRANK_ANGLE",  # rad
    "CRANK_RATE",  # rad/s
    "BATON_ANGLE",  # rad
    "BATON_RATE",  # rad/s
    "PLAYER_FORCE",  # N, force applied at the tip during the last sub-step
    "FRICTION_FORCE",  # N at the tip during the last sub-step (+ = pushing the tip down)
    "IN_CONTACT",  # 1 while the ball touches the bell
    "ONSET_TIME",  # s, engine time of the current contact's onset
    "ONSET_VELOCITY",  # m/s of the ball at that onset
    "ONSET_FLAGS",  # event flags captured at onset
    "REPORTED",  # 1 once the current contact has been reported (resting clapper)
    "SETTLED",  # 1 once the baton has come to rest at détente since the last strike
    "CALM_TIME",  # s the baton has stayed at rest within the détente band, so far
    "QUIET_TIME",  # s every body has been (almost) still with no force on the baton
    "ASLEEP",  # 1 while the bell rests untouched: the kernel skips it until a force comes
)

# --- inputs -----------------------------------------------------------------------------------
_INPUT_NAMES = (
    "FORCE",  # N at the tip, down +
    "FINGER_TARGET",  # m, tip position a virtual finger follows (used when FINGER_STIFFNESS > 0)
    "FINGER_SPEED",  # m/s, the target's speed (the target moves during the call)
    "FINGER_STIFFNESS",  # N/m; 0 disables the finger
    "FINGER_DAMPING",  # N·s/m
)

_OUTPUT_NAMES = (
    "CLAPPER_ANGLE",
    "CLAPPER_RATE",
    "CRANK_ANGLE",
    "CRANK_RATE",
    "BATON_ANGLE",
    "BATON_RATE",
    "TIP_POSITION",  # m, arc length of the tip from détente, down +
    "TIP_VELOCITY",  # m/s
    "BATON_CABLE_TENSION",
    "CLAPPER_CABLE_TENSION",  # N
    "UPPER_FELT_FORCE",
    "LOWER_FELT_FORCE",
    "BELL_FORCE",
    "DAMPER_FORCE",  # N
    "PLAYER_FORCE",
    "FRICTION_FORCE",  # N at the tip
    "RESTING",  # 1 while the clapper rests on (damps) the bell
)

# Row indices (kept literal so that mypy and readers see them; tests check them).
P_BATON_TIP_ARM = 0
P_BATON_CABLE_ARM = 1
P_BATON_INERTIA = 2
P_BATON_MOMENT = 3
P_BATON_TILT = 4
P_BATON_FULL_STROKE = 5
P_CRANK_BATON_ARM = 6
P_CRANK_CLAPPER_ARM = 7
P_CRANK_INERTIA = 8
P_CRANK_MOMENT = 9
P_CRANK_REST = 10
P_CLAPPER_CABLE_ARM = 11
P_CLAPPER_BALL_ARM = 12
P_CLAPPER_INERTIA = 13
P_CLAPPER_MOMENT = 14
P_CLAPPER_REST = 15
P_CLAPPER_BELL = 16
P_CLAPPER_DAMPER = 17
P_SPRING_SENSE = 18
P_SPRING_PRELOAD = 19
P_SPRING_STIFFNESS = 20
P_FRICTION_BREAKAWAY = 21
P_FRICTION_GROWTH = 22
P_VISCOUS = 23
P_CABLE_STIFFNESS = 24
P_CABLE_DAMPING = 25
P_UPPER_FELT_K = 26
P_UPPER_FELT_N = 27
P_UPPER_FELT_A = 28
P_LOWER_FELT_K = 29
P_LOWER_FELT_N = 30
P_LOWER_FELT_A = 31
P_BELL_K = 32
P_BELL_N = 33
P_BELL_A = 34
P_DAMPER_K = 35
P_DAMPER_N = 36
P_DAMPER_A = 37
P_RESTING_AFTER = 38

S_CRANK_ANGLE = 0
S_CRANK_RATE = 1
S_BATON_ANGLE = 2
S_BATON_RATE = 3
S_PLAYER_FORCE = 4
S_FRICTION_FORCE = 5
S_IN_CONTACT = 6
S_ONSET_TIME = 7
S_ONSET_VELOCITY = 8
S_ONSET_FLAGS = 9
S_REPORTED = 10
S_SETTLED = 11
S_CALM_TIME = 12
S_QUIET_TIME = 13
S_ASLEEP = 14

U_FORCE = 0
U_FINGER_TARGET = 1
U_FINGER_SPEED = 2
U_FINGER_STIFFNESS = 3
U_FINGER_DAMPING = 4

O_CLAPPER_ANGLE = 0
O_CLAPPER_RATE = 1
O_CRANK_ANGLE = 2
O_CRANK_RATE = 3
O_BATON_ANGLE = 4
O_BATON_RATE = 5
O_TIP_POSITION = 6
O_TIP_VELOCITY = 7
O_BATON_CABLE_TENSION = 8
O_CLAPPER_CABLE_TENSION = 9
O_UPPER_FELT_FORCE = 10
O_LOWER_FELT_FORCE = 11
O_BELL_FORCE = 12
O_DAMPER_FORCE = 13
O_PLAYER_FORCE = 14
O_FRICTION_FORCE = 15
O_RESTING = 16

N_PARAMS = len(_PARAM_NAMES)
N_STATE = len(_STATE_NAMES)
N_INPUTS = len(_INPUT_NAMES)
N_OUTPUTS = len(_OUTPUT_NAMES)
PARAM_NAMES = tuple(n.lower() for n in _PARAM_NAMES)
STATE_NAMES = tuple(n.lower() for n in _STATE_NAMES)
INPUT_NAMES = tuple(n.lower() for n in _INPUT_NAMES)
OUTPUT_NAMES = tuple(n.lower() for n in _OUTPUT_NAMES)

# --- events -----------------------------------------------------------------------------------
EV_BELL, EV_FLAGS, EV_KIND = 0, 1, 2  # columns of events_i
KIND_IMPACT, KIND_END = 0, 1  # a strike's two events: the ball meets the bell; it leaves or rests
EV_TIME, EV_VELOCITY, EV_DURATION = 0, 1, 2  # columns of events_f
FLAG_STILL_MOVING = 1  # the baton had not settled at détente since the previous strike
FLAG_RESTING = 2  # the clapper stayed on the bell: it damps the sound
EVENT_CAPACITY = 512

# The baton counts as settled once it has stayed this long inside this band around détente.
SETTLE_BAND_M = 1e-3
SETTLE_SPEED_M_S = 1e-2
SETTLE_HOLD_S = 0.02

# A bell falls asleep (is no longer integrated) once untouched and this still for this long; any
# force on its baton wakes it. Most bells of an instrument are asleep most of the time.
SLEEP_SPEED_M_S = 1e-5
SLEEP_AFTER_S = 0.05

# kernel status codes
OK = 0
EVENT_OVERFLOW = 1
