from common.node import run

run("services.driver.node", "driver")
