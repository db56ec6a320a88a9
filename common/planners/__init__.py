"""Non-learning baselines of section 6.3: Random and SP (shortest path by a genetic algorithm)."""

from disastervc.common.planners.flight import FlightConfig, TourFlight, collection_range_m, flights_action
from disastervc.common.planners.random_policy import RandomPolicy
from disastervc.common.planners.sp_ga import (
    SPGAConfig,
    SPGAPolicy,
    assign_pois,
    ga_tour,
    nearest_neighbour_tour,
    plan_tours,
    tour_length_m,
)

__all__ = [
    "FlightConfig", "RandomPolicy", "SPGAConfig", "SPGAPolicy", "TourFlight", "assign_pois",
    "collection_range_m", "flights_action", "ga_tour", "nearest_neighbour_tour", "plan_tours",
    "tour_length_m",
]
