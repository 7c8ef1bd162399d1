"""What the Push-T tasks and their expert share about gym-pusht's pymunk space: its sizes, and Dynamic Push-T's ball
(the paper's appendix), added the same way to the task's space and to the expert's shadow copy."""

from __future__ import annotations

import math
from typing import Any

WORKSPACE = 512.0
AGENT_RADIUS = 15.0  # gym-pusht's add_circle
BALL_RADIUS = 12.0
BALL_SPEED = 100.0  # units per second, the paper's
BALL_MASS = 0.5  # the T weighs 1
BALL_COLOR = (255, 140, 0, 255)  # orange
BALL_COLLISION_TYPE = 7  # gym-pusht's shapes are type 0


def constant_speed(body: Any, gravity: Any, damping: float, dt: float) -> None:
    """pymunk velocity update that keeps the ball at BALL_SPEED: it travels at 100 units/s between bounces and
    leaves every bounce (off a wall, the agent or the T) at that speed."""
    vx, vy = body.velocity
    speed = math.hypot(vx, vy)
    if speed < 1e-6:
        angle = body.angle
        vx, vy, speed = math.cos(angle), math.sin(angle), 1.0
    body.velocity = (vx * BALL_SPEED / speed, vy * BALL_SPEED / speed)


def elastic_contact(arbiter: Any, space: Any, data: Any) -> bool:
    arbiter.restitution = 1.0
    arbiter.friction = 0.0
    return True


def add_ball(space: Any, position: tuple[float, float], velocity: tuple[float, float]) -> Any:
    """The ball as a pymunk body in ``space``. Every contact of the ball is elastic and frictionless; the other
    shapes keep gym-pusht's elasticity (0), so the T's own contacts with the walls and the agent are unchanged."""
    import pymunk

    body = pymunk.Body(BALL_MASS, pymunk.moment_for_circle(BALL_MASS, 0, BALL_RADIUS))
    body.position = position
    body.velocity = velocity
    body.velocity_func = constant_speed
    shape = pymunk.Circle(body, BALL_RADIUS)
    shape.color = BALL_COLOR
    shape.collision_type = BALL_COLLISION_TYPE
    space.add(body, shape)
    space.add_wildcard_collision_handler(BALL_COLLISION_TYPE).pre_solve = elastic_contact
    return body
