# Example AI2-THOR tasks (ALFRED-style task types; format in mart_dist/envs/ai2thor/tasks.py).
# Kitchens are FloorPlan1-30; sub-tasks default to the type's decomposition.
tasks:
  - {id: fp1-mug-coffeemachine, split: train, scene: FloorPlan1, type: pick_and_place, object: Mug, receptacle: CoffeeMachine}
  - {id: fp2-apple-fridge, split: train, scene: FloorPlan2, type: pick_and_place, object: Apple, receptacle: Fridge}
  - {id: fp3-plate-cabinet, split: train, scene: FloorPlan3, type: pick_clean_then_place, object: Plate, receptacle: Cabinet}
  - {id: fp4-tomato-countertop, split: train, scene: FloorPlan4, type: pick_cool_then_place, object: Tomato, receptacle: CounterTop}
  - {id: fp5-potato-diningtable, split: train, scene: FloorPlan5, type: pick_heat_then_place, object: Potato, receptacle: DiningTable}
  - {id: fp6-navigate-toaster, split: train, scene: FloorPlan6, type: navigate, object: Toaster}
  - {id: fp11-mug-sinkbasin, split: test, scene: FloorPlan11, type: pick_and_place, object: Mug, receptacle: SinkBasin}
  - {id: fp12-bowl-cabinet, split: test, scene: FloorPlan12, type: pick_clean_then_place, object: Bowl, receptacle: Cabinet}
  - {id: fp13-egg-countertop, split: test, scene: FloorPlan13, type: pick_cool_then_place, object: Egg, receptacle: CounterTop}
  - {id: fp14-apple-diningtable, split: test, scene: FloorPlan14, type: pick_heat_then_place, object: Apple, receptacle: DiningTable}
  - id: fp15-dishsponge-plate-cabinet
    split: test
    scene: FloorPlan15
    type: pick_and_place
    object: DishSponge
    receptacle: Plate
    instruction: navigate to the dish sponge, put it on the plate
