"""A cart whose route planner is heavy Python: it runs in the host's worker process
(``process_fork``), so the 50 Hz Control loop keeps its time while it computes."""

from __future__ import annotations

import heapq

from ladder import CartDefinition, LadderLogic, lower_io, upper_io, use_ladder_logic

GRID = 120  # cells a side; a wall with one gap in the middle of the map


def plan_route(start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """The shortest 4-connected route on the grid (A*): CPU-bound, tens of milliseconds.

    At the top level of its module: the worker process finds it by name."""
    def blocked(cell: tuple[int, int]) -> bool:
        x, y = cell
        return x == GRID // 2 and y != GRID // 2

    frontier = [(0, start)]
    came_from: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
    cost = {start: 0}
    while frontier:
        _, cell = heapq.heappop(frontier)
        if cell == goal:
            break
        x, y = cell
        for step in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if not (0 <= step[0] < GRID and 0 <= step[1] < GRID) or blocked(step):
                continue
            new_cost = cost[cell] + 1
            if new_cost < cost.get(step, 1 << 30):
                cost[step] = new_cost
                came_from[step] = cell
                estimate = abs(goal[0] - step[0]) + abs(goal[1] - step[1])
                heapq.heappush(frontier, (new_cost + estimate, step))
    route, cell = [], goal
    while cell is not None:
        route.append(cell)
        cell = came_from.get(cell)
    return route[::-1]


class PlannerCart(CartDefinition):
    goal_x = upper_io(GRID - 1, minimum=0, maximum=GRID - 1, description="goal cell, x")
    goal_y = upper_io(GRID - 1, minimum=0, maximum=GRID - 1, description="goal cell, y")
    route_cells = lower_io(0, description="cells of the latest route; 0 until one is planned")
    plans = lower_io(0, description="routes planned so far")

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["PlannerCart"]):
        def operation(self, iteration: int) -> None:
            pass  # follows the latest route (left out here); it must keep its 50 Hz

    @use_ladder_logic(interval_ms=500)
    class Planner(LadderLogic["PlannerCart"]):
        def operation(self, iteration: int) -> None:
            goal = (self.cart.goal_x, self.cart.goal_y)
            # Sent unless the previous route has not come back yet; never waits for it.
            self.process_fork(plan_route, (0, 0), goal, on_result=self.take_route)

        def take_route(self, route: list[tuple[int, int]]) -> None:
            # On this loop's own thread, before a later operation().
            self.cart.route_cells = len(route)
            self.cart.plans += 1
