from common.node import run

run("services.router.node", "router")
