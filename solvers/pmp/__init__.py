"""Pontryagin (PMP) shooting backends: the barrier-Hamiltonian conditions (17) solved for U.

For inputs U = col(u_0 … u_{N−1}) and z_0 = x̂ (17d), with the Hamiltonian

    H_k = ℓ_k(z_k, u_k) + λ_{k+1}ᵀ h(z_k, u_k) − γ (b1(u_k) + b2(u_k)),
    ℓ_k = Σ_i c_i r_iᵀ diag(W_i,k) r_i,   E = Σ_i c_i r_i,Nᵀ diag(W_i,N) r_i,N,
    b1 = Σ_j log(u(j) − lbu(j)),  b2 = Σ_j log(ubu(j) − u(j))   (infinite bounds skipped),

    states      z_{k+1} = h(z_k, u_k)                       (17a), h = ocp.dynamics
    costates    λ_N = ∇E(z_N)                                (17c)
                λ_k = ∇_z ℓ_k + (∂h/∂z)ᵀ λ_{k+1}             the exact discrete adjoint of h
    stationarity H_ω,k = ∇_u ℓ_k + (∂h/∂u)ᵀ λ_{k+1} − γ ∇(b1 + b2) = 0      (17e)

The paper prints the costate recursion (17b) in its Euler form λ_k = λ_{k+1} + H_ξᵀ Δt
(h = z + Δt f); here it is the adjoint of whatever h the OCP uses, so that H_ω is
exactly the gradient of the barrier objective Φ(U) = Σ c_i J_i(U) − γ Σ_k (b1 + b2)(u_k)
of the single-shooting problem, its Jacobian is Φ's Hessian, and the solution is the
NLP backends' solution up to the barrier bias (→ 0 with γ: O(γ) where a bound's multiplier
is well away from 0, O(√γ) on a bound that is barely active, e.g. an input that hardly
affects the cost).

Methods (``PMPSolver(name, options, method=...)``; backends pmp-newton, pmp-cgmres):

* ``newton``: Newton on the N·nu equations H_ω(U) = 0. The step solves (∇²Φ) d = −H_ω in O(N)
  by a Riccati recursion over the stages (solvers.pmp.riccati: the multiple-shooting KKT
  system linearised along the forward-simulated trajectory, the Hamiltonian's exact stage
  Hessians; where a pivot is not positive definite, the same with a Marquardt shift relative to
  each input's own curvature (not beside state equalities), and the Gauss-Newton ones where that
  is not either), one compiled call per iteration (a second one where the exact Hessian is
  indefinite; ``jit``). C/GMRES's first step and its corrections use the same Newton step.
  The line search follows the curve u_k(α) = ū_k + α k̃_k + K_k (z_k − z̄_k)
  along the nonlinear dynamics, K_k the recursion's feedback gains and k̃ chosen so that it
  leaves U along d, shortened by the fraction-to-boundary rule (U stays strictly inside the
  bounds), with Armijo backtracking on Φ (with state equalities, where that rule shortens the step, first along the
  projected path, each input kept within the rule's share of its gaps). From a cold start (a guess without costates) the
  barrier weight is decreased geometrically, ``gamma_init``, ``gamma_init``·``gamma_factor``, …
  down to γ; a warm start solves at γ directly (beside state equalities, one that fails there is solved again from
  the guess along those levels: solvers.pmp.augmented). Converged: |H_ω| ≤ ``tol``·max(1, ‖∇f‖∞) (scaled
  with the level) plus the barrier term's rounding error, or a Newton step below 1e-12 relative,
  or a predicted decrease of Φ below 1e3·eps·|Φ|. (At an active bound the curvature γ/gap² is
  ~1e10 and the Jacobian's condition ~1e13, so ‖H_ω‖∞ stalls at 1e-3 … 1 while U is
  accurate to ~1e-11: stats["stationarity"] is dominated by those components.)
* ``cgmres``: Ohtsuka's continuation/GMRES, one update per closed-loop step. The residual
  is made to decay along the closed loop, F_t = (1 − ζΔt) F_{t−1} (dF/dt = −ζF sampled
  at the period Δt): from the guess U_s (the controller's previous solution shifted by one
  stage, guess.U) and the current data θ_t = (x̂, P, c), GMRES solves

      F_U(U_s, θ_t) ΔU = −F(U_s, θ_t) + (1 − ζΔt) F_{t−1}        (F_{t−1} shifted alike)

  with forward-difference products (F(U_s + h v) − F(U_s))/h for the model part of F_U
  (the barrier part is diagonal and applied exactly), right-preconditioned by the
  Jacobian's diagonal (the barrier's at U_s plus the model's, kept from the Newton
  initialisation), then U = U_s + ΔU with each component shortened by the
  fraction-to-boundary rule. Parameters (options): ``zeta_dt`` = ζΔt (dimensionless,
  0 < ζΔt ≤ 1; default 1: the update is an inexact Newton step on the current data; the
  solver does not know Δt), ``fd_step`` = h (default 1e-6, the length of the perturbation
  in U), ``krylov_dim`` = k (GMRES iterations, fixed per problem; default 0: ⌈N·nu/8⌉ kept in
  [15, 20], the rule measured in solvers.pmp.cgmres.krylov_dimension; with k = N·nu the update
  is Newton's step). The whole update (k + 2 sweeps, GMRES, the outputs) is one CasADi
  function compiled to C (``jit``, default true, when a compiler is at hand; the library is
  cached on disk by the function's hash, solvers.compiled), see solvers.pmp.cgmres. The solver keeps F_{t−1} and the preconditioner between calls, per OCP.
  On the first call (nothing kept, or a guess without costates: the controller's cold
  start or a reset) it runs Newton to convergence. An update is one step by design:
  ``success`` means a finite iterate strictly inside the bounds whose residual ‖H_ω‖∞ (in
  stats["stationarity"]) is at most CONTINUATION_STATIONARITY = 1e-2 times max(1, ‖∇f‖∞) at
  the start of the Newton solve that began the continuation (Newton's own tolerance scale,
  kept through the warm restarts below), and with state equalities whose multiplier step ρ_x ‖g‖∞
  (μ ← μ + ρ_x g, below) is within the same bound. An update beyond it (the state jumped further than
  one linearised step follows: measurement noise, a far-off start with saturated inputs) is
  corrected by at most ``corrections`` (default 20) Newton iterations at the current data from
  the update; back within the bound, the step is a success with status "continuation
  corrected: …", ``iterations`` = 1 + the Newton iterations, and the continuation goes on from
  there with the preconditioner's curvature taken anew. Otherwise (or with corrections = 0)
  it is reported as ``success = False``, status "continuation drift: …", and the next call
  starts over with Newton (solvers/pmp/solver.py states the measurements).

Objective bounds J_j ≤ δ_j (LO stage 2, (18b)) are handled by an augmented-Lagrangian
outer loop: minimise Φ + Σ_j (max(0, ν_j + ρ(J_j − δ_j))² − ν_j²)/(2ρ) by Newton, then
ν_j ← max(0, ν_j + ρ(J_j − δ_j)), until |max(J_j − δ_j, −ν_j/ρ)| ≤ ``al_tol``·max(1, |δ_j|);
ρ starts at ``al_rho`` and grows ×10 whenever that violation falls by less than 4×.
ν (≥ 0) is the multiplier of J_j ≤ δ_j in L = f + ν(J_j − δ_j), as in result.nu; the
barrier biases it by O(γ) relative to the exactly constrained problem's. Both methods use
Newton here (no continuation of the AL problem), warm-started at γ from a guess with costates.

State bounds (solvers.pmp.states; the paper's PMP has input bounds only): an inequality bound on
z_k (k = 1 … N, e.g. ṡ of the path dynamics (39)) is a log-barrier term of ℓ_k (E for z_N), in the
costates, H_ω and the Riccati blocks alike; the line search rejects a trial whose rollout leaves
the interior, and a start outside is solved with a relaxed barrier until an iterate is inside. An
equality (lb = ub: the terminal set ξ̃_N = 0 of (27)) is an augmented-Lagrangian term μᵀg + (ρ_x/2)‖g‖²
in the AL loop below (``al_rho_states``, ``al_tol``); C/GMRES updates μ ← μ + ρ_x g once per step.
A terminal inequality g(z_N) ≤ 0 returns "unsupported: terminal inequality".

Result multipliers, in the IPOPT backend's convention (L = f + λ_gᵀ (z_{k+1} − h(z_k, u_k))
+ λ_0ᵀ(z_0 − x̂)): lam_dyn = −λ (row k = −λ_k, k = 0 … N); lam_u = the barrier-implied
bound multipliers γ/(ubu − u) − γ/(u − lbu) (> 0 near the upper bound, < 0 near the
lower); lam_z the same for the state barriers, μ on the state equalities (0 without state
bounds). stats: "stationarity" = ‖H_ω‖∞ at the returned U (γ as solved),
"gamma", and for C/GMRES "gmres_iterations" (k) and "gmres_residual" (‖b − F_U ΔU‖ reached).

Modules: bounds (the input bounds and the barrier's terms), states (the state bounds' terms),
functions (the compiled sweeps),
riccati (the structured Newton step), newton (Newton and the barrier homotopy), augmented (the AL loop), cgmres (the update),
solver (the backend object). This module holds the backend records.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from problems.errors import ScenarioError
from problems.validate import flag, integer, number, tolerance
from solvers.options import Options, option
from solvers.pmp.functions import Functions, Theta
from solvers.pmp.solver import PMPSolver
from solvers.registry import Backend, Capabilities, Stat, register

__all__ = ["STATS", "Functions", "PMPOptions", "PMPSolver", "Theta"]


def _unit_interval(key: str, value: Any) -> float:
    value = number(key, value, positive=True)
    if value > 1.0:
        raise ScenarioError(key, f"must be in (0, 1], got {value:g}")
    return value


def _below_one(key: str, value: Any) -> float:
    value = number(key, value, positive=True)
    if value >= 1.0:
        raise ScenarioError(key, f"must be in (0, 1), got {value:g}")
    return value


@dataclass(frozen=True)
class PMPOptions(Options):
    gamma: float = option(1e-4, lambda k, v: number(k, v, positive=True), "barrier weight γ, as in the paper")
    tol: float = option(1e-8, tolerance, "‖H_ω‖∞ ≤ tol·max(1, ‖∇f‖∞) at the start")
    max_iter: int = option(100, lambda k, v: integer(k, v, 1, 100_000), "Newton iterations per barrier level")
    gamma_init: float = option(1.0, lambda k, v: number(k, v, positive=True), "first barrier level from a cold start")
    gamma_factor: float = option(0.1, _below_one, "barrier level decrease, in (0, 1)")
    zeta_dt: float = option(1.0, _unit_interval, "C/GMRES: ζΔt, in (0, 1]")
    fd_step: float = option(1e-6, lambda k, v: number(k, v, positive=True), "C/GMRES: difference step h")
    krylov_dim: int = option(0, lambda k, v: integer(k, v, 0, 1000),
                             "C/GMRES: Krylov dimension; 0: ⌈N·nu/8⌉ kept in [15, 20] (solvers.pmp.cgmres.krylov_dimension)")
    corrections: int = option(20, lambda k, v: integer(k, v, 0, 1000),
                              "C/GMRES: Newton iterations at most that correct an update past the drift bound; "
                              "0: the update is reported as drift")
    jit: bool = option(True, flag, "compile Newton's stage blocks and Riccati recursion, and C/GMRES's update, to C "
                                   "(the virtual machine without a compiler)")
    al_rho: float = option(1e-2, lambda k, v: number(k, v, positive=True), "initial AL penalty ρ (×10 on slow progress)")
    al_tol: float = option(1e-9, tolerance, "AL stopping tolerance on the objective bounds and the state equalities")
    al_rho_states: float = option(1e6, lambda k, v: number(k, v, positive=True),
                                  "initial AL penalty ρ_x of the state equalities (terminal sets; ×10 on slow progress)")
    al_max_outer: int = option(100, lambda k, v: integer(k, v, 1, 100_000), "AL outer iterations")


_PMP_CAPABILITIES = Capabilities(objective_bounds=True, state_bounds=True, multipliers=True, rti=False)
_BARRIER = "solves the log-barrier approximation (17) with γ = 1e-4: objective O(γ) above the exact problem's"
STATS = {"stationarity": Stat("-", "‖H_ω‖∞ at the returned U (γ as solved)"), "gamma": Stat("-", "barrier weight γ")}
register(Backend(
    name="pmp-newton", method="barrier PMP (17): exact discrete adjoint, Newton on H_ω = 0 by a Riccati recursion, "
                              "line search along the feedback rollout",
    options=PMPOptions, factory=lambda name, options: PMPSolver(name, options, "newton"),
    capabilities=_PMP_CAPABILITIES, agreement_tol=1e-3, approximate=_BARRIER, stats=STATS,
))
register(Backend(
    name="pmp-cgmres", method="C/GMRES (Ohtsuka) on the same equations: one continuation update per step",
    options=PMPOptions, factory=lambda name, options: PMPSolver(name, options, "cgmres"),
    capabilities=_PMP_CAPABILITIES, agreement_tol=1e-3,
    approximate=_BARRIER + "; one continuation update per step, not converged (a step whose ‖H_ω‖∞ exceeds 1e-2 "
                           "of the gradient scale is corrected by at most `corrections` (20) Newton iterations, "
                           "'continuation corrected', else reported as a failure, 'continuation drift')",
    stats={**STATS, "gmres_iterations": Stat("-", "Krylov dimension used (fixed per problem: the option, or its default rule)"),
           "gmres_residual": Stat("-", "‖b − F_U ΔU‖ GMRES reached")},
))
