from common.node import run

run("services.controller.node", "controller")
