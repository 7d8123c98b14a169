from common.node import run
from services.world.node import main

run(main, "world")
