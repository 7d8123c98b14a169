from common.node import run

run("services.world.node", "world")
