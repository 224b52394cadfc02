"""The one OR-tools min-max routing model, used by the mTSP planner and the oracle.

Open multi-vehicle routes over a cost matrix in metres: rows/columns 0..V-1 are the vehicles'
starts, the rest are places each visited once; a dummy end reached for free makes the routes
open; a global span cost makes the longest route dominate the objective (min-max). Costs go to
OR-tools as an integer matrix (centimetres), evaluated in C++ with no Python call per arc.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from ortools.constraint_solver import pywrapcp, routing_enums_pb2

ROUTE_SCALE = 100  # OR-tools wants integer costs: centimetres
# The greedy descent stops at its local optimum; the wall-clock limit is only a safety net, set far
# above any solve seen (tens of ms), so a loaded machine never cuts a search short and changes a route.
SAFETY_LIMIT_S = 30.0


@dataclass(frozen=True)
class RouteSearch:
    span_coefficient: int = 100
    metaheuristic: str = "GREEDY_DESCENT"  # a routing_enums_pb2.LocalSearchMetaheuristic name
    solution_limit: int | None = None  # bounds the local search by solutions seen (machine-independent)
    time_limit_s: float = SAFETY_LIMIT_S


@dataclass(frozen=True)
class Routes:
    routes: list[list[int]]  # per vehicle, the visited place indices into the cost matrix (starts left out)
    solved: bool  # OR-tools returned a solution (else every route is empty)
    hit_time_limit: bool  # the safety time limit stopped the search (the result may then depend on the machine)


def min_max_routes(cost_m: np.ndarray, n_vehicles: int, search: RouteSearch = RouteSearch()) -> Routes:
    n = cost_m.shape[0]
    end = n  # the dummy end
    big = np.zeros((n + 1, n + 1), np.int64)
    big[:n, :n] = np.round(np.minimum(cost_m, 1e6) * ROUTE_SCALE).astype(np.int64)
    manager = pywrapcp.RoutingIndexManager(n + 1, n_vehicles, list(range(n_vehicles)), [end] * n_vehicles)
    routing = pywrapcp.RoutingModel(manager)
    cb = routing.RegisterTransitMatrix(big.tolist())
    routing.SetArcCostEvaluatorOfAllVehicles(cb)
    routing.AddDimension(cb, 0, int(big.max()) * (n + 1) + 1, True, "distance")
    routing.GetDimensionOrDie("distance").SetGlobalSpanCostCoefficient(search.span_coefficient)
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    params.local_search_metaheuristic = getattr(routing_enums_pb2.LocalSearchMetaheuristic, search.metaheuristic)
    if search.solution_limit is not None:
        params.solution_limit = search.solution_limit
    params.time_limit.FromMilliseconds(int(search.time_limit_s * 1000))
    t0 = time.perf_counter()
    sol = routing.SolveWithParameters(params)
    hit = time.perf_counter() - t0 >= 0.98 * search.time_limit_s
    routes: list[list[int]] = [[] for _ in range(n_vehicles)]
    if sol is None:
        return Routes(routes, False, hit)
    for v in range(n_vehicles):
        idx = sol.Value(routing.NextVar(routing.Start(v)))
        while not routing.IsEnd(idx):
            routes[v].append(manager.IndexToNode(idx))
            idx = sol.Value(routing.NextVar(idx))
    return Routes(routes, True, hit)
