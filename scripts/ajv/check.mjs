// Ajv in strict mode over the wire contract: every schema of a folder compiles under JSON Schema 2020-12 with
// all of Ajv's strict restrictions (no union types, no keyword without its type, required properties defined,
// no unknown keywords or formats), and validates its own examples and the messages given.
//
//   node scripts/ajv/check.mjs SCHEMA_DIR [MESSAGES.json]
//
// MESSAGES.json: a JSON array of [schema name, message] pairs (tests/test_schemas.py writes it from real
// recordings and live replies). Prints one line per problem and a summary; exit 0 when all is valid, 1 otherwise.
import { readFileSync, readdirSync } from "node:fs";
import { createRequire } from "node:module";
import { join } from "node:path";
import Ajv2020 from "ajv/dist/2020.js";
import addFormats from "ajv-formats";

const [dir, messagesFile] = process.argv.slice(2);
if (!dir) {
  console.error("usage: node check.mjs SCHEMA_DIR [MESSAGES.json]");
  process.exit(2);
}
const ajv = new Ajv2020({ strict: true, strictRequired: true, allErrors: true });
addFormats(ajv);
const problems = [];
const validators = {};
let examples = 0;
for (const file of readdirSync(dir).filter((f) => f.endsWith(".schema.json")).sort()) {
  const name = file.slice(0, -".schema.json".length);
  const schema = JSON.parse(readFileSync(join(dir, file), "utf8"));
  try {
    validators[name] = ajv.compile(schema);
  } catch (err) {
    problems.push(`${name}: does not compile in strict mode: ${err.message}`);
    continue;
  }
  for (const [k, example] of (schema.examples ?? []).entries()) {
    examples += 1;
    if (!validators[name](example)) problems.push(`${name}: example ${k}: ${ajv.errorsText(validators[name].errors)}`);
  }
}
let messages = 0;
if (messagesFile) {
  for (const [k, [name, message]] of JSON.parse(readFileSync(messagesFile, "utf8")).entries()) {
    messages += 1;
    const validate = validators[name];
    if (!validate) problems.push(`message ${k}: no valid schema ${name}`);
    else if (!validate(message)) problems.push(`message ${k} (${name}): ${ajv.errorsText(validate.errors)}`);
  }
}
for (const p of problems) console.log(p);
const version = createRequire(import.meta.url)("ajv/package.json").version;
console.log(`ajv ${version} (JSON Schema 2020-12, strict mode): ${Object.keys(validators).length} schemas compiled, ` +
  `${examples} examples, ${messages} messages; ${problems.length} problems`);
process.exit(problems.length ? 1 : 0);
