# Every subtask string of "arrange the tableware" (paper §4.1). Nothing else in the project hard-codes them:
# code asks trisystem.vocabulary for them.
task: arrange_tableware
instruction: arrange the tableware
terminal: task completed
memory:
  completed: "{subtask} completed"
  accident: accident happened
  stagnation: stagnation timeout

# The layouts an episode can start from (paper §4.1), in this order: the twin seeds each layout from its index.
scenarios:
  - {name: ordered, text: "objects laid out in order, cups on the right"}
  - {name: scattered, text: "objects scattered over the table"}
  - {name: left_cup, text: "a cup beyond the right arm's reach (out of distribution for training)"}
  - {name: fallen, text: "ordered, and a cup is knocked over during the episode"}

# The paper's phrasing. `object` is what the subtask moves, `target` where it ends up.
subtasks:
  - text: pick and place the large bowl
    object: large_bowl
    target: plate
  - text: pick and place the small bowl
    object: small_bowl
    target: large_bowl
  - text: pick and place the cup
    object: cup
    target: cup
  - text: right the fallen cup
    object: cup
    recovery: true

# Arm-explicit phrasing for the Table-2 ablation ("pick and place the <side> <obj> with <arm>").
# `base` names the subtask above that it refines; `side` picks one of two like objects by position.
arm_explicit:
  - {text: pick and place the large bowl with the left arm, base: pick and place the large bowl, arm: left}
  - {text: pick and place the large bowl with the right arm, base: pick and place the large bowl, arm: right}
  - {text: pick and place the small bowl with the left arm, base: pick and place the small bowl, arm: left}
  - {text: pick and place the small bowl with the right arm, base: pick and place the small bowl, arm: right}
  - {text: pick and place the left cup with the left arm, base: pick and place the cup, arm: left, side: left}
  - {text: pick and place the left cup with the right arm, base: pick and place the cup, arm: right, side: left}
  - {text: pick and place the right cup with the left arm, base: pick and place the cup, arm: left, side: right}
  - {text: pick and place the right cup with the right arm, base: pick and place the cup, arm: right, side: right}
  - {text: right the fallen cup with the left arm, base: right the fallen cup, arm: left}
  - {text: right the fallen cup with the right arm, base: right the fallen cup, arm: right}
