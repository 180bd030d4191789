# Every subtask string of "tidy up the desk" (paper §4.1, the second task). Same schema as arrange_tableware.yaml.
task: tidy_desk
instruction: tidy up the desk
terminal: task completed
memory:
  completed: "{subtask} completed"
  accident: accident happened
  stagnation: stagnation timeout

# The layouts an episode can start from, in this order: the twin seeds each layout from its index.
scenarios:
  - {name: flat, text: "the bag lies flat, a bottle on either side of it"}
  - {name: crumpled, text: "the bag lies crumpled, a bottle on either side of it"}
  - {name: folded, text: "the bag is folded over itself, a bottle on either side of it"}

# The paper's four steps, in its order. `object` keys the twin's goal check (robot_agent/twin/tidy_task.py):
# bag = its mouth open; bottle_1 / bottle_2 = one / both bottles inside the bag ("the first bottle" is whichever
# goes in first); tissue = the tissue inside. `target` is where the object ends up.
subtasks:
  - text: flatten and open the bag
    object: bag
  - text: put the first bottle in the bag
    object: bottle_1
    target: bag
  - text: put the second bottle in the bag
    object: bottle_2
    target: bag
  - text: put the tissue in the bag
    object: tissue
    target: bag
  # the bag collapsed shut with something still to go in
  - text: open the bag again
    object: bag
    recovery: true
